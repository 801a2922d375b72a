//! Shared helpers of the examples and end-to-end tests (not a public API).

use candle_radet::Fusion;

/// `--fusion` / `--method` of the examples: how candidate boxes become
/// detections.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FusionArg {
    /// Score-weighted voting within IoU clusters (the official default).
    Vote,
    /// Voting, but at most one cluster (instance) per class.
    #[value(alias = "global_vote")]
    GlobalVote,
    /// Plain per-class NMS on cls·iou (the paper's baseline).
    Nms,
}

impl From<FusionArg> for Fusion {
    fn from(f: FusionArg) -> Self {
        match f {
            FusionArg::Vote => Fusion::Vote,
            FusionArg::GlobalVote => Fusion::GlobalVote,
            FusionArg::Nms => Fusion::Nms,
        }
    }
}

impl std::fmt::Display for FusionArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use clap::ValueEnum;
        let v = self.to_possible_value().expect("no skipped variants");
        f.write_str(v.get_name())
    }
}
