//! Sharded BOP runs: split a test set into N parts that run anywhere (a
//! cluster's job array), then merge their results into what one run gives.
//!
//! **The shard rule.** Image `(scene_id, im_id)` belongs to shard
//! `floor(h · N / 2^64) + 1` with `h = splitmix64(scene_id << 32 | im_id)`
//! (Vigna's SplitMix64 finaliser, [`image_hash`]). The shard of an image
//! depends on its own ids and N only: adding, dropping or reordering other
//! images, rerunning, or running on other machines never moves it. A hash
//! does not alias with regular id patterns (BOP target subsets often take
//! every k-th image, which `im_id mod N` would pile into a few shards); the
//! counts are binomial, e.g. 1000 images in 8 shards give 125 ± 10 each.
//!
//! **Files.** A shard writes its BOP results (a plain results list, valid
//! on its own) and a manifest next to it, `<stem>_shard.json`
//! ([`ShardManifest`]): which shard of how many, the split, the whole run's
//! image count and [`image_set_digest`], this shard's images (also those
//! without detections) and the settings that must agree (weights, test
//! config, categories). [`merge`] refuses missing, repeated or overlapping
//! shards and shards of different runs, and orders the results as an
//! unsharded run writes them (images in `(scene, im)` order, each image's
//! detections in their own order).
//!
//! ```
//! use candle_radet::bop::shard::{merge, Shard, ShardManifest, ShardPart};
//! use serde_json::json;
//! let all: Vec<(u32, u32)> = (0..20).map(|i| (1, i)).collect();
//! let parts: Vec<ShardPart> = (1..=3)
//!     .map(|i| {
//!         let shard = Shard::new(i, 3).unwrap();
//!         ShardPart {
//!             path: format!("r{i}.json").into(),
//!             manifest: ShardManifest::new(shard, "test", &all, json!({"weights": "w"})),
//!             results: vec![],
//!         }
//!     })
//!     .collect();
//! assert_eq!(merge(&parts).unwrap().images, all);
//! assert!(merge(&parts[..2]).unwrap_err().to_string().contains("missing shard 3"));
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::results::{read_results, write_results, BopResult};
use crate::fsutil::write_bytes_atomic;
use crate::{Error, Result};

/// The `format` of the manifests this version writes and reads.
pub const MANIFEST_FORMAT: &str = "radet-bop-shard/1";

/// Shard `index` of `count` (1-based, as `--shard I/N` and job-array task
/// ids count).
///
/// ```
/// use candle_radet::bop::shard::Shard;
/// let s: Shard = "2/5".parse().unwrap();
/// assert_eq!((s.index(), s.count(), s.to_string()), (2, 5, "2/5".to_string()));
/// assert!("0/5".parse::<Shard>().is_err() && "6/5".parse::<Shard>().is_err());
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shard {
    index: u32,
    count: u32,
}

impl Shard {
    /// Shard `index` of `count`; `1 <= index <= count`.
    pub fn new(index: u32, count: u32) -> Result<Self> {
        if count == 0 || index == 0 || index > count {
            return Err(Error::ShardSpec {
                spec: format!("{index}/{count}"),
                reason: "needs 1 <= I <= N".into(),
            });
        }
        Ok(Self { index, count })
    }

    /// The whole set as one shard.
    pub fn all() -> Self {
        Self { index: 1, count: 1 }
    }

    pub fn index(&self) -> u32 {
        self.index
    }

    pub fn count(&self) -> u32 {
        self.count
    }

    /// Whether image `(scene_id, im_id)` is in this shard.
    pub fn contains(&self, scene_id: u32, im_id: u32) -> bool {
        shard_of(scene_id, im_id, self.count) == self.index
    }

    /// This shard's images of `images`, in their order.
    pub fn select(&self, images: &[(u32, u32)]) -> Vec<(u32, u32)> {
        images
            .iter()
            .copied()
            .filter(|&(s, i)| self.contains(s, i))
            .collect()
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |reason: &str| Error::ShardSpec {
            spec: s.to_string(),
            reason: reason.to_string(),
        };
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| bad("expected I/N, e.g. 3/8"))?;
        let num = |v: &str| {
            v.trim()
                .parse::<u32>()
                .map_err(|_| bad("expected I/N, e.g. 3/8"))
        };
        let (i, n) = (num(i)?, num(n)?);
        Self::new(i, n).map_err(|_| bad("needs 1 <= I <= N"))
    }
}

/// SplitMix64 of `scene_id << 32 | im_id`: the hash behind the shard rule.
///
/// ```
/// use candle_radet::bop::shard::image_hash;
/// assert_eq!(image_hash(0, 0), 0xe220a8397b1dcdaf); // splitmix64(0)
/// ```
pub fn image_hash(scene_id: u32, im_id: u32) -> u64 {
    let mut z =
        ((u64::from(scene_id) << 32) | u64::from(im_id)).wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The shard (1..=`count`) of image `(scene_id, im_id)`; `count` 0 counts as 1.
pub fn shard_of(scene_id: u32, im_id: u32, count: u32) -> u32 {
    let n = u128::from(count.max(1));
    ((u128::from(image_hash(scene_id, im_id)) * n) >> 64) as u32 + 1
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h = (h ^ u64::from(b)).wrapping_mul(FNV_PRIME);
    }
    h
}

/// A fingerprint of a set of images (order and repeats do not matter):
/// FNV-1a 64 of the sorted `(scene, im)` pairs as little-endian u32s.
pub fn image_set_digest(images: &[(u32, u32)]) -> String {
    let set: BTreeSet<_> = images.iter().copied().collect();
    let mut h = FNV_OFFSET;
    for (s, i) in set {
        h = fnv1a(h, &s.to_le_bytes());
        h = fnv1a(h, &i.to_le_bytes());
    }
    format!("fnv1a64:{h:016x}")
}

/// A fingerprint of a file's bytes (FNV-1a 64 and the length), to tell
/// whether shards ran the same weights. Not a cryptographic hash.
pub fn file_digest(path: impl AsRef<Path>) -> Result<String> {
    let path = path.as_ref();
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut buf = vec![0u8; 1 << 20];
    let (mut h, mut len) = (FNV_OFFSET, 0u64);
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h = fnv1a(h, &buf[..n]);
        len += n as u64;
    }
    Ok(format!("fnv1a64:{h:016x}:{len}"))
}

/// What a shard ran, stored next to its results as `<stem>_shard.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardManifest {
    /// [`MANIFEST_FORMAT`].
    pub format: String,
    /// This shard's index, 1..=`num_shards`.
    pub shard: u32,
    pub num_shards: u32,
    /// The BOP split (`test`, …).
    pub split: String,
    /// Images of the whole run (all shards).
    pub total_images: usize,
    /// [`image_set_digest`] of the whole run's images.
    pub images_digest: String,
    /// This shard's images, sorted, including those without detections.
    pub images: Vec<(u32, u32)>,
    /// Anything that must be the same in every shard (weights fingerprint,
    /// test config, categories); compared as a whole.
    pub settings: serde_json::Value,
}

impl ShardManifest {
    /// The manifest of `shard` of a run over `all_images`.
    pub fn new(
        shard: Shard,
        split: &str,
        all_images: &[(u32, u32)],
        settings: serde_json::Value,
    ) -> Self {
        let set: BTreeSet<_> = all_images.iter().copied().collect();
        let all: Vec<_> = set.into_iter().collect();
        Self {
            format: MANIFEST_FORMAT.into(),
            shard: shard.index(),
            num_shards: shard.count(),
            split: split.into(),
            total_images: all.len(),
            images_digest: image_set_digest(&all),
            images: shard.select(&all),
            settings,
        }
    }
}

/// `<dir>/<stem>_shard.json` next to a results file.
pub fn manifest_path(results: impl AsRef<Path>) -> PathBuf {
    let results = results.as_ref();
    let stem = results
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "results".into());
    results.with_file_name(format!("{stem}_shard.json"))
}

/// Writes a shard's results and then its manifest (each atomically: a
/// manifest on disk means its results are complete).
pub fn write_shard(
    results_path: impl AsRef<Path>,
    manifest: &ShardManifest,
    results: &[BopResult],
) -> Result<()> {
    let results_path = results_path.as_ref();
    write_results(results_path, results)?;
    let mpath = manifest_path(results_path);
    let json = serde_json::to_vec_pretty(manifest).map_err(|source| Error::EvalJson {
        path: mpath.clone(),
        source,
    })?;
    write_bytes_atomic(&mpath, &json)
}

/// One shard's results and manifest.
#[derive(Clone, Debug)]
pub struct ShardPart {
    /// The results file (named in errors).
    pub path: PathBuf,
    pub manifest: ShardManifest,
    pub results: Vec<BopResult>,
}

/// Reads a shard's results file and the manifest next to it.
pub fn read_shard(results_path: impl AsRef<Path>) -> Result<ShardPart> {
    let path = results_path.as_ref().to_path_buf();
    let mpath = manifest_path(&path);
    if !mpath.is_file() {
        return Err(Error::Shard {
            path,
            msg: format!(
                "no shard manifest {} next to it (was it written by `bop --shard I/N`?)",
                mpath.display()
            ),
        });
    }
    let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
    let manifest: ShardManifest =
        serde_json::from_str(&text).map_err(|source| Error::EvalJson {
            path: mpath.clone(),
            source,
        })?;
    let results = read_results(&path)?;
    Ok(ShardPart {
        path,
        manifest,
        results,
    })
}

/// Shards joined back into one run.
#[derive(Clone, Debug, PartialEq)]
pub struct Merged {
    pub num_shards: u32,
    pub split: String,
    pub settings: serde_json::Value,
    /// All images of the run, sorted (the order an unsharded run uses).
    pub images: Vec<(u32, u32)>,
    /// All results, in the order an unsharded run writes them.
    pub results: Vec<BopResult>,
}

/// Where two settings values first differ (`a.b.c`), for error messages.
fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: &str) -> String {
    use serde_json::Value as V;
    match (a, b) {
        (V::Object(x), V::Object(y)) => {
            let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let (va, vb) = (x.get(k), y.get(k));
                if va != vb {
                    let path = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    };
                    return match (va, vb) {
                        (Some(va), Some(vb)) => first_difference(va, vb, &path),
                        _ => format!("`{path}` is in only one of them"),
                    };
                }
            }
            format!("`{at}`")
        }
        _ => format!("`{at}` is {a} here, {b} there"),
    }
}

/// Joins the shards of one run. Every shard 1..=N must be there exactly
/// once, from the same run (shard count, split, image set, settings), each
/// holding only its own images' results; otherwise an [`Error::Shard`]
/// naming the file says what is wrong.
pub fn merge(parts: &[ShardPart]) -> Result<Merged> {
    let first = parts.first().ok_or_else(|| {
        Error::InvalidArgument("merging shards needs at least one results file".into())
    })?;
    let fm = &first.manifest;
    let err = |p: &ShardPart, msg: String| Error::Shard {
        path: p.path.clone(),
        msg,
    };
    let mut by_index: BTreeMap<u32, &ShardPart> = BTreeMap::new();
    let mut owner: BTreeMap<(u32, u32), &ShardPart> = BTreeMap::new();
    for p in parts {
        let m = &p.manifest;
        if m.format != MANIFEST_FORMAT {
            return Err(err(
                p,
                format!(
                    "manifest format `{}`, this version reads `{MANIFEST_FORMAT}`",
                    m.format
                ),
            ));
        }
        let shard = Shard::new(m.shard, m.num_shards)
            .map_err(|e| err(p, format!("bad shard in the manifest: {e}")))?;
        if m.num_shards != fm.num_shards {
            return Err(err(
                p,
                format!(
                    "is shard {shard} but {} is shard {}/{}: different shard counts",
                    first.path.display(),
                    fm.shard,
                    fm.num_shards
                ),
            ));
        }
        if m.split != fm.split
            || m.total_images != fm.total_images
            || m.images_digest != fm.images_digest
        {
            return Err(err(
                p,
                format!(
                    "is from a different run than {}: split `{}`, {} images ({}) vs split `{}`, {} images ({})",
                    first.path.display(),
                    m.split,
                    m.total_images,
                    m.images_digest,
                    fm.split,
                    fm.total_images,
                    fm.images_digest
                ),
            ));
        }
        if m.settings != fm.settings {
            return Err(err(
                p,
                format!(
                    "ran with other settings than {}: {}",
                    first.path.display(),
                    first_difference(&m.settings, &fm.settings, "")
                ),
            ));
        }
        if let Some(other) = by_index.insert(m.shard, p) {
            return Err(err(
                p,
                format!(
                    "shard {shard} is given twice (also {}): the shards overlap",
                    other.path.display()
                ),
            ));
        }
        let mut own = BTreeSet::new();
        for &(s, i) in &m.images {
            if !shard.contains(s, i) {
                return Err(err(
                    p,
                    format!("lists scene {s} image {i}, which the shard rule puts in shard {}/{}, not {shard}", shard_of(s, i, m.num_shards), m.num_shards),
                ));
            }
            if let Some(other) = owner.insert((s, i), p) {
                return Err(err(
                    p,
                    format!(
                        "scene {s} image {i} is also in {}: the shards overlap",
                        other.path.display()
                    ),
                ));
            }
            own.insert((s, i));
        }
        if let Some(r) = p
            .results
            .iter()
            .find(|r| !own.contains(&(r.scene_id, r.image_id)))
        {
            return Err(err(
                p,
                format!(
                    "has a result for scene {} image {}, which is not one of this shard's images",
                    r.scene_id, r.image_id
                ),
            ));
        }
    }
    let missing: Vec<String> = (1..=fm.num_shards)
        .filter(|i| !by_index.contains_key(i))
        .map(|i| i.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(err(
            first,
            format!(
                "missing shard{} {} of {}",
                if missing.len() > 1 { "s" } else { "" },
                missing.join(", "),
                fm.num_shards
            ),
        ));
    }
    let images: Vec<(u32, u32)> = owner.keys().copied().collect();
    if images.len() != fm.total_images || image_set_digest(&images) != fm.images_digest {
        return Err(err(
            first,
            format!(
                "the shards hold {} images, not the run's {} ({})",
                images.len(),
                fm.total_images,
                fm.images_digest
            ),
        ));
    }
    // Images in sorted order, each image's detections in their own order.
    let mut results: Vec<BopResult> = by_index
        .values()
        .flat_map(|p| p.results.iter().cloned())
        .collect();
    results.sort_by_key(|r| (r.scene_id, r.image_id));
    Ok(Merged {
        num_shards: fm.num_shards,
        split: fm.split.clone(),
        settings: fm.settings.clone(),
        images,
        results,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_splitmix64() {
        // The first output of SplitMix64 seeded with 0, and of seed 1.
        assert_eq!(image_hash(0, 0), 0xe220_a839_7b1d_cdaf);
        assert_eq!(image_hash(0, 1), 0x910a_2dec_8902_5cc1);
        // The rule recomputed independently (in Python) gives these shards.
        let s1: Vec<u32> = (0..8).map(|i| shard_of(1, i, 3)).collect();
        assert_eq!(s1, [3, 1, 3, 2, 2, 1, 1, 1]);
        assert_eq!(
            (shard_of(48, 1, 8), shard_of(48, 2, 8), shard_of(3, 100, 5)),
            (8, 3, 5)
        );
    }
}
