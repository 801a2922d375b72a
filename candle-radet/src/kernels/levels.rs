//! Several pyramid levels stored one after another per image (`[B, Σ
//! C·h·w]`), as the levels ops read and write them.

use candle_core::{bail, Result, Tensor};

/// One `[B, C, h, w]` per level of `x` (`[B, Σ C·h·w]`, level after
/// level, as [`PackedConv::forward_levels`] reads and writes them): views of
/// `x` for one image.
pub(crate) fn split_levels(x: &Tensor, c: usize, levels: &[(usize, usize)]) -> Result<Vec<Tensor>> {
    let b = x.dim(0)?;
    let mut off = 0;
    levels
        .iter()
        .map(|&(h, w)| {
            let l = x.narrow(1, off, c * h * w)?.reshape((b, c, h, w));
            off += c * h * w;
            l
        })
        .collect()
}

/// The levels ops' per-level path: `f` on each level of `x`, the results
/// stacked the same way. Checks first that `x` is `[B, Σ c·h·w]`.
pub(crate) fn map_levels(
    x: &Tensor,
    c: usize,
    levels: &[(usize, usize)],
    what: &str,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    check_levels(x, c, levels, what)?;
    let outs: Vec<Tensor> = split_levels(x, c, levels)?
        .iter()
        .map(|l| f(l)?.flatten_from(1))
        .collect::<Result<_>>()?;
    Tensor::cat(&outs, 1)
}

/// That `x` is `[B, Σ c·h·w]` for `levels`.
pub(crate) fn check_levels(
    x: &Tensor,
    c: usize,
    levels: &[(usize, usize)],
    what: &str,
) -> Result<()> {
    let (_, len) = x.dims2()?;
    let per: usize = levels.iter().map(|&(h, w)| c * h * w).sum();
    if len != per {
        bail!("{what}: levels input has {len} values per image, {levels:?} with {c} channels need {per}");
    }
    Ok(())
}
