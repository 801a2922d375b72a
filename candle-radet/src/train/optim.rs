//! The official optimiser, on plain `f32` slices: AdamW with PyTorch's
//! semantics, `clip_grad_norm_`, and mmcv's OneCycle schedule
//! (`configs/base/default_runtime.py`).

use rayon::prelude::*;

use crate::error::{Error, Result};

/// AdamW settings (official values by default).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.05,
        }
    }
}

/// One parameter's moments.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    pub exp_avg: Vec<f32>,
    pub exp_avg_sq: Vec<f32>,
}

/// AdamW state: the step count and the moments of each parameter (in the
/// caller's parameter order).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    pub cfg: AdamWConfig,
    /// Steps taken so far.
    pub step: u64,
    pub moments: Vec<Moments>,
}

impl AdamW {
    /// Zero moments for parameters of the given sizes.
    pub fn new(cfg: AdamWConfig, sizes: &[usize]) -> Self {
        Self {
            cfg,
            step: 0,
            moments: sizes
                .iter()
                .map(|&n| Moments {
                    exp_avg: vec![0.0; n],
                    exp_avg_sq: vec![0.0; n],
                })
                .collect(),
        }
    }

    /// One step of `torch.optim.AdamW` (torch 1.10 `_functional.adamw`) at
    /// learning rate `lr`: per parameter `θ ← θ·(1 − lr·wd)`, then the Adam
    /// update with bias correction, `θ ← θ − lr/bc1 · m / (√v / √bc2 + eps)`.
    /// Arithmetic is f32 like PyTorch's, scalars computed in f64.
    ///
    /// ```
    /// use candle_radet::train::optim::{AdamW, AdamWConfig};
    /// let mut opt = AdamW::new(AdamWConfig { weight_decay: 0.0, ..Default::default() }, &[1]);
    /// let mut p = vec![1.0f32];
    /// opt.step(&mut [&mut p[..]], &[&[0.5f32][..]], 0.1).unwrap();
    /// // First step: m̂/√v̂ = sign(g), so θ moves by lr.
    /// assert!((p[0] - 0.9).abs() < 1e-6);
    /// ```
    pub fn step(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]], lr: f64) -> Result<()> {
        if params.len() != self.moments.len() || grads.len() != params.len() {
            return Err(Error::Train(format!(
                "AdamW holds {} parameters, got {} parameters and {} gradients",
                self.moments.len(),
                params.len(),
                grads.len()
            )));
        }
        for (i, ((p, g), m)) in params.iter().zip(grads).zip(&self.moments).enumerate() {
            if p.len() != g.len() || p.len() != m.exp_avg.len() {
                return Err(Error::Train(format!(
                    "AdamW parameter {i}: {} values, {} gradient values, {} moments",
                    p.len(),
                    g.len(),
                    m.exp_avg.len()
                )));
            }
        }
        self.step += 1;
        let c = &self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        let decay = (1.0 - lr * c.weight_decay) as f32;
        let b1 = c.beta1 as f32;
        let b2 = c.beta2 as f32;
        let (ob1, ob2) = ((1.0 - c.beta1) as f32, (1.0 - c.beta2) as f32);
        let sqrt_bc2 = bc2.sqrt() as f32;
        let eps = c.eps as f32;
        let step_size = (lr / bc1) as f32;
        // Elementwise, so the bits do not depend on how the work is split:
        // runs of at most CHUNK values of every parameter, on all threads.
        const CHUNK: usize = 1 << 15;
        let mut runs = Vec::new();
        for ((p, g), m) in params.iter_mut().zip(grads).zip(&mut self.moments) {
            // Equal runs of at most CHUNK (at least one element each).
            let chunk = p.len().div_ceil(p.len().div_ceil(CHUNK).max(1)).max(1);
            runs.extend(
                p.chunks_mut(chunk)
                    .zip(g.chunks(chunk))
                    .zip(m.exp_avg.chunks_mut(chunk))
                    .zip(m.exp_avg_sq.chunks_mut(chunk)),
            );
        }
        runs.into_par_iter().for_each(|(((p, g), ea), eas)| {
            for (((p, &gk), m), v) in p.iter_mut().zip(g).zip(ea).zip(eas) {
                *p *= decay;
                *m = *m * b1 + gk * ob1;
                *v = *v * b2 + gk * gk * ob2;
                let denom = v.sqrt() / sqrt_bc2 + eps;
                *p -= step_size * (*m / denom);
            }
        });
        Ok(())
    }
}

/// `torch.nn.utils.clip_grad_norm_(max_norm, norm_type=2)`: the L2 norm `n`
/// of all gradients together; if `max_norm / (n + 1e-6) < 1` every gradient
/// is scaled by it. Returns `n` (before clipping).
///
/// ```
/// use candle_radet::train::optim::clip_grad_norm;
/// let mut g = vec![vec![3.0f32], vec![4.0f32]];
/// let n = clip_grad_norm(&mut g.iter_mut().map(|v| &mut v[..]).collect::<Vec<_>>(), 1.0);
/// assert_eq!(n, 5.0);
/// assert!((g[0][0] - 0.6).abs() < 1e-6 && (g[1][0] - 0.8).abs() < 1e-6);
/// ```
pub fn clip_grad_norm(grads: &mut [&mut [f32]], max_norm: f64) -> f64 {
    // Each gradient's sum on a thread of its own, the sums then added in
    // order: the same bits as one thread.
    let sums: Vec<f64> = grads
        .par_iter()
        .map(|g| g.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>())
        .collect();
    let total = sums.iter().sum::<f64>().sqrt();
    let coef = max_norm / (total + 1e-6);
    if coef < 1.0 {
        let c = coef as f32;
        grads
            .par_iter_mut()
            .for_each(|g| g.iter_mut().for_each(|v| *v *= c));
    }
    total
}

/// mmcv 1.3's `OneCycleLrUpdaterHook` with `anneal_strategy='linear'`,
/// `three_phase=False`: from `max_lr / div` up to `max_lr` over iterations
/// `0 ..= pct·total − 1`, then down to `max_lr / div / final_div` at
/// iteration `total − 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct OneCycle {
    pub max_lr: f64,
    /// `total_steps` (the official configs: 100,100 for 100,000 iterations).
    pub total_steps: u64,
    pub pct_start: f64,
    pub div_factor: f64,
    pub final_div_factor: f64,
}

impl OneCycle {
    /// The official schedule shape for `max_lr` over `total_steps`.
    pub fn new(max_lr: f64, total_steps: u64) -> Self {
        Self {
            max_lr,
            total_steps,
            pct_start: 0.05,
            div_factor: 25.0,
            final_div_factor: 1e4,
        }
    }

    /// The learning rate of (0-based) iteration `iter`, exactly as mmcv's
    /// `get_lr`: phases `[end, start factor, end factor]` of
    /// `[pct·total − 1, 1, div]` and `[total − 1, div, 1/final_div]` on the
    /// base `max_lr / div`, linear in `(iter − start) / (end − start)`.
    ///
    /// ```
    /// use candle_radet::train::optim::OneCycle;
    /// let s = OneCycle::new(4e-4, 100_100);
    /// assert!((s.lr(0) - 4e-4 / 25.0).abs() < 1e-15);
    /// assert!((s.lr(5004) - 4e-4).abs() < 1e-15); // end of warm-up: 0.05·100100 − 1
    /// assert!((s.lr(100_099) - 4e-4 / 25.0 / 1e4).abs() < 1e-15);
    /// ```
    pub fn lr(&self, iter: u64) -> f64 {
        let base = self.max_lr / self.div_factor;
        let phases = [
            (
                self.pct_start * self.total_steps as f64 - 1.0,
                1.0,
                self.div_factor,
            ),
            (
                self.total_steps as f64 - 1.0,
                self.div_factor,
                1.0 / self.final_div_factor,
            ),
        ];
        let cur = iter as f64;
        let mut start = 0.0;
        for (end, s, e) in phases {
            if cur <= end {
                // A phase of zero length (pct·total = 1: warm-up ends at
                // iteration 0) is at its end; mmcv divides by zero there.
                let pct = if end > start {
                    (cur - start) / (end - start)
                } else {
                    1.0
                };
                return base * s + (base * e - base * s) * pct;
            }
            start = end;
        }
        // Past the last phase mmcv's value is undefined; hold the final rate.
        base / self.final_div_factor
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_length_warm_up_is_finite() {
        // 0.05 · 20 − 1 = 0: the warm-up phase spans no iteration.
        let s = OneCycle::new(4e-4, 20);
        assert!((s.lr(0) - 4e-4).abs() < 1e-15);
        assert!((0..25).all(|i| s.lr(i).is_finite() && s.lr(i) > 0.0));
    }

    #[test]
    fn adamw_matches_a_hand_computed_second_step() {
        let cfg = AdamWConfig::default();
        let mut opt = AdamW::new(cfg.clone(), &[2]);
        let mut p = vec![0.5f32, -1.0];
        let lr = 1e-3;
        let g1 = [0.2f32, -0.1];
        let g2 = [-0.3f32, 0.4];
        opt.step(&mut [&mut p[..]], &[&g1[..]], lr).unwrap();
        opt.step(&mut [&mut p[..]], &[&g2[..]], lr).unwrap();
        // f64 reference of the same recursion.
        let mut q = [0.5f64, -1.0];
        let (mut m, mut v) = ([0f64; 2], [0f64; 2]);
        for (t, g) in [(1, g1), (2, g2)] {
            for k in 0..2 {
                let gk = g[k] as f64;
                q[k] *= 1.0 - lr * 0.05;
                m[k] = 0.9 * m[k] + 0.1 * gk;
                v[k] = 0.999 * v[k] + 0.001 * gk * gk;
                let bc1 = 1.0 - 0.9f64.powi(t);
                let bc2 = 1.0 - 0.999f64.powi(t);
                q[k] -= lr / bc1 * m[k] / ((v[k] / bc2).sqrt() + 1e-8);
            }
        }
        for k in 0..2 {
            assert!((p[k] as f64 - q[k]).abs() < 1e-6, "{p:?} {q:?}");
        }
        assert_eq!(opt.step, 2);
        assert!(opt.step(&mut [&mut p[..]], &[&g1[..1]], lr).is_err());
    }

    #[test]
    fn clipping_only_above_the_limit() {
        let mut a = vec![1.0f32, 2.0];
        let n = clip_grad_norm(&mut [&mut a[..]], 35.0);
        assert!((n - 5f64.sqrt()).abs() < 1e-12);
        assert_eq!(a, vec![1.0, 2.0]);
        let mut b = [30.0f32, 40.0];
        let n = clip_grad_norm(&mut [&mut b[..]], 35.0);
        assert_eq!(n, 50.0);
        let after = ((b[0] as f64).powi(2) + (b[1] as f64).powi(2)).sqrt();
        assert!((after - 35.0).abs() < 1e-4, "{after}");
    }

    #[test]
    fn one_cycle_phases() {
        let s = OneCycle::new(4e-4, 100_100);
        // Warm-up end is the float 5004.0 (0.05 · 100100 − 1).
        let lr = |i| s.lr(i);
        assert!((lr(2502) - (1.6e-5 + (4e-4 - 1.6e-5) * 2502.0 / 5004.0)).abs() < 1e-15);
        assert!(lr(5005) < lr(5004));
        let tail = 4e-4 / 25.0 / 1e4;
        let mid = 4e-4 + (tail - 4e-4) * (50_000.0 - 5004.0) / (100_099.0 - 5004.0);
        assert!((lr(50_000) - mid).abs() < 1e-15);
        assert!((lr(200_000) - tail).abs() < 1e-15);
        // Small runs: 100 steps, warm-up over iterations 0..=4.
        let s = OneCycle::new(1e-3, 100);
        assert!((s.lr(4) - 1e-3).abs() < 1e-15);
        assert!(s.lr(3) < 1e-3 && s.lr(5) < 1e-3);
    }
}
