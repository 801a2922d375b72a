//! Training: the official RADet training step (SPEC §6) and what feeds it.
//!
//! Data flows: a dataset gives [`TrainSample`]s (decoded, resized, augmented)
//! → visibility maps (GT masks, MBD, or none for centre sampling) →
//! [`crate::assign`] → per-cell targets → the network in training mode →
//! losses → backward → AdamW.

pub mod augment;
pub mod data;
pub mod losses;
pub mod net;
pub mod optim;
pub mod prep;
pub mod targets;
pub mod trainer;

/// One augmented training image and its ground truth, ready for the sampler.
///
/// Produced by the data pipeline, consumed by the training step; the two
/// sides agree on nothing else.
#[derive(Clone, Debug)]
pub struct TrainSample {
    /// RGB, already resized (ratio kept, into the training size) and augmented.
    pub image: image::RgbImage,
    /// Amodal boxes `[x1, y1, x2, y2]` in this image's pixels.
    pub boxes: Vec<[f32; 4]>,
    /// 0-based class index of each box.
    pub labels: Vec<usize>,
    /// The visible mask of each box, the image's size (non-zero = visible);
    /// `None` when the dataset has no masks (then only MBD or centre sampling).
    pub masks: Option<Vec<image::GrayImage>>,
    /// Where it came from (e.g. `train_pbr/000001/000042`), for messages.
    pub source: String,
}

/// A source of training samples: a dataset and its augmentation.
///
/// `sample` must draw all its randomness from `seed`, so that a run is
/// reproducible from its seed whatever the number of threads.
pub trait SampleSource: Send + Sync {
    /// Number of usable samples.
    fn len(&self) -> usize;
    /// Whether there are no samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Sample `index` (< `len()`), augmented with randomness from `seed` only.
    fn sample(&self, index: usize, seed: u64) -> crate::Result<TrainSample>;
    /// The classes in label order: `(BOP category id, name)`.
    fn categories(&self) -> Vec<(u32, String)>;
}

/// SplitMix64: a tiny, well-mixed hash for deriving independent seeds.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Runs `f` in a rayon pool of `threads` threads (tests of thread-count
/// independence).
#[cfg(test)]
pub(crate) fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool")
        .install(f)
}

/// `n` values uniform in `[-0.5, 0.5)` from `seed` (test data).
#[cfg(test)]
pub(crate) fn uniform(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = splitmix64(s);
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect()
}

/// The dataset indices of batch `iter` (0-based) of a run.
///
/// Batches walk epoch-wise permutations of `0..len` drawn from `seed` (a
/// Fisher–Yates shuffle on [`splitmix64`]), so any iteration's batch can be
/// recomputed on resume without replaying the run.
pub fn batch_indices(len: usize, batch: usize, seed: u64, iter: u64) -> Vec<usize> {
    if len == 0 {
        return Vec::new();
    }
    let start = iter as u128 * batch as u128;
    let mut out = Vec::with_capacity(batch);
    let mut cached: Option<(u128, Vec<usize>)> = None;
    for k in 0..batch as u128 {
        let pos = start + k;
        let epoch = pos / len as u128;
        let within = (pos % len as u128) as usize;
        if cached.as_ref().map(|c| c.0) != Some(epoch) {
            cached = Some((epoch, epoch_permutation(len, seed, epoch as u64)));
        }
        out.push(cached.as_ref().expect("set above").1[within]);
    }
    out
}

/// The augmentation seed of the `k`-th sample of batch `iter`.
pub fn sample_seed(seed: u64, iter: u64, k: usize) -> u64 {
    splitmix64(splitmix64(seed ^ 0x0005_EED0_FA11) ^ splitmix64(iter).rotate_left(17) ^ k as u64)
}

fn epoch_permutation(len: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut p: Vec<usize> = (0..len).collect();
    let mut s = splitmix64(seed ^ splitmix64(epoch ^ 0xE90C));
    for i in (1..len).rev() {
        s = splitmix64(s);
        let j = (s % (i as u64 + 1)) as usize;
        p.swap(i, j);
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_cover_each_epoch_once() {
        let len = 7;
        let mut seen: Vec<usize> = (0..7).flat_map(|i| batch_indices(len, 3, 42, i)).collect();
        // 21 draws = three epochs of 7; each epoch is a permutation.
        for e in seen.chunks_mut(7) {
            let mut v = e.to_vec();
            v.sort();
            assert_eq!(v, (0..7).collect::<Vec<_>>());
        }
        assert_ne!(batch_indices(len, 3, 42, 0), batch_indices(len, 3, 43, 0));
        assert_eq!(batch_indices(len, 3, 42, 5), batch_indices(len, 3, 42, 5));
    }

    #[test]
    fn sample_seeds_differ() {
        let a: std::collections::HashSet<u64> = (0..50)
            .flat_map(|i| (0..8).map(move |k| sample_seed(1, i, k)))
            .collect();
        assert_eq!(a.len(), 400);
    }
}
