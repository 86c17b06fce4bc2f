//! 3D rotary position tables for the video tokens (diffusers `get_3d_rotary_pos_embed`,
//! released `Rotary3DPositionEmbeddingMixin_withact.__init__`) and their application.

use super::config::RopeGrid;
use crate::Result;
use candle_core::{DType, Device, Tensor, D};

/// RoPE base frequency (`theta` in both implementations).
pub const ROPE_THETA: f64 = 10_000.0;

/// cos/sin tables of one latent grid, f32, `[frames * h * w, head_dim]` with every frequency
/// repeated twice adjacently (as both upstreams store them). Build once, reuse every step.
#[derive(Debug, Clone)]
pub struct RopeTables {
    pub cos: Tensor,
    pub sin: Tensor,
    /// (frames, h, w) in patches.
    pub grid: (usize, usize, usize),
}

/// Python's `round()` (half to even), used by `get_resize_crop_region_for_grid`.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 {
        2.0 * (x / 2.0).round()
    } else {
        r
    }
}

/// diffusers pipelines `get_resize_crop_region_for_grid((h, w), base_w, base_h)`.
pub fn resize_crop_region(
    grid: (usize, usize),
    base_w: usize,
    base_h: usize,
) -> ((f64, f64), (f64, f64)) {
    let (tw, th) = (base_w as f64, base_h as f64);
    let (h, w) = (grid.0 as f64, grid.1 as f64);
    let (rh, rw) = if h / w > th / tw {
        (th, round_half_even(th / h * w))
    } else {
        (round_half_even(tw / w * h), tw)
    };
    let top = round_half_even((th - rh) / 2.0);
    let left = round_half_even((tw - rw) / 2.0);
    ((top, left), (top + rh, left + rw))
}

/// `torch.linspace(start, end, n)` positions, computed in f64.
fn linspace(start: f64, end: f64, n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![start];
    }
    let step = (end - start) / (n - 1) as f64;
    (0..n).map(|i| start + step * i as f64).collect()
}

/// Positions along (t, h, w) for a grid of `frames x gh x gw` patches.
///
/// `Diffusers`: `get_3d_rotary_pos_embed(grid_type="linspace")` over the crop region that
/// `CogVideoXImageToVideoPipeline._prepare_rotary_positional_embeddings` computes against the
/// base grid `(sample_height / p, sample_width / p)`. `Integer`: `arange` grids (released code).
pub fn positions(
    mode: RopeGrid,
    grid: (usize, usize, usize),
    base_hw: (usize, usize),
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (f, gh, gw) = grid;
    match mode {
        RopeGrid::Integer => (
            (0..f).map(|i| i as f64).collect(),
            (0..gh).map(|i| i as f64).collect(),
            (0..gw).map(|i| i as f64).collect(),
        ),
        RopeGrid::Diffusers => {
            let ((top, left), (bottom, right)) = resize_crop_region((gh, gw), base_hw.1, base_hw.0);
            // Upstream quirk: the stop is `stop * (n - 1) / n`, not `start + (stop - start)...`.
            let ph = linspace(top, bottom * (gh as f64 - 1.0) / gh as f64, gh);
            let pw = linspace(left, right * (gw as f64 - 1.0) / gw as f64, gw);
            let pt = linspace(0.0, f as f64 * (f as f64 - 1.0) / f as f64, f);
            (pt, ph, pw)
        }
    }
}

/// Per-axis inverse frequencies `1 / theta^(2k / dim)`, k < dim / 2, rounded to f32 as upstream.
fn inv_freqs(dim: usize) -> Vec<f32> {
    (0..dim / 2)
        .map(|k| (1.0 / ROPE_THETA.powf((2 * k) as f64 / dim as f64)) as f32)
        .collect()
}

impl RopeTables {
    /// Builds the tables for `grid` = (frames, h, w) patches; head_dim split t/h/w =
    /// hd/4, 3hd/8, 3hd/8.
    pub fn new(
        head_dim: usize,
        grid: (usize, usize, usize),
        mode: RopeGrid,
        base_hw: (usize, usize),
        device: &Device,
    ) -> Result<Self> {
        let (dt, dh) = (head_dim / 4, head_dim / 8 * 3);
        let (pt, ph, pw) = positions(mode, grid, base_hw);
        let (ft, fh) = (inv_freqs(dt), inv_freqs(dh));
        let n = grid.0 * grid.1 * grid.2;
        let half = head_dim / 2;
        let mut cos = Vec::with_capacity(n * head_dim);
        let mut sin = Vec::with_capacity(n * head_dim);
        // Angles as f32 products (torch.outer in f32), then cos/sin in f32.
        let mut row = vec![0f32; half];
        for &t in &pt {
            for &y in &ph {
                for &x in &pw {
                    let mut j = 0;
                    for &fr in &ft {
                        row[j] = t as f32 * fr;
                        j += 1;
                    }
                    for &fr in &fh {
                        row[j] = y as f32 * fr;
                        j += 1;
                    }
                    for &fr in &fh {
                        row[j] = x as f32 * fr;
                        j += 1;
                    }
                    for &a in &row {
                        cos.extend([a.cos(), a.cos()]);
                        sin.extend([a.sin(), a.sin()]);
                    }
                }
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (n, head_dim), device)?,
            sin: Tensor::from_vec(sin, (n, head_dim), device)?,
            grid,
        })
    }

    /// Tables given by the caller (`[N, head_dim]` each, e.g. from a pipeline); stored as f32.
    pub fn from_tensors(cos: &Tensor, sin: &Tensor, grid: (usize, usize, usize)) -> Result<Self> {
        let n = grid.0 * grid.1 * grid.2;
        for (name, t) in [("rope_cos", cos), ("rope_sin", sin)] {
            if t.rank() != 2 || t.dim(0)? != n {
                return Err(crate::Error::msg(format!(
                    "{name}: expected [{n}, head_dim] for a {}x{}x{} token grid, got {:?}",
                    grid.0,
                    grid.1,
                    grid.2,
                    t.dims()
                )));
            }
        }
        Ok(Self {
            cos: cos.to_dtype(DType::F32)?.contiguous()?,
            sin: sin.to_dtype(DType::F32)?.contiguous()?,
            grid,
        })
    }

    /// Number of video tokens covered.
    pub fn len(&self) -> usize {
        self.grid.0 * self.grid.1 * self.grid.2
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Rotates interleaved pairs of `x` `[B, heads, N, hd]` (f32):
    /// `(a, b) -> (a cos - b sin, b cos + a sin)` as diffusers `apply_rotary_emb(use_real_unbind_dim=-1)`
    /// and SAT `t * cos + rotate_half(t) * sin`. Written with plain ops so it is differentiable.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, n, d) = x.dims4()?;
        let pairs = x.reshape((b, h, n, d / 2, 2))?;
        let a = pairs.narrow(D::Minus1, 0, 1)?;
        let bb = pairs.narrow(D::Minus1, 1, 1)?;
        // rotate_half: (x0, x1) -> (-x1, x0)
        let rot = Tensor::cat(&[&bb.neg()?, &a], D::Minus1)?.reshape((b, h, n, d))?;
        let cos = self.cos.narrow(0, 0, n)?;
        let sin = self.sin.narrow(0, 0, n)?;
        Ok((x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_region_matches_upstream_examples() {
        // 480x720 native: full grid; 768x1360: top = round(2.5) = 2 (half to even).
        assert_eq!(
            resize_crop_region((30, 45), 45, 30),
            ((0.0, 0.0), (30.0, 45.0))
        );
        assert_eq!(
            resize_crop_region((48, 85), 45, 30),
            ((2.0, 0.0), (27.0, 45.0))
        );
        // 16x16 grid on the 30x45 base: crop (0,8)-(30,38).
        assert_eq!(
            resize_crop_region((16, 16), 45, 30),
            ((0.0, 8.0), (30.0, 38.0))
        );
    }

    #[test]
    fn integer_grid_first_rows_and_rotation() {
        let r = RopeTables::new(16, (2, 2, 2), RopeGrid::Integer, (2, 2), &Device::Cpu).unwrap();
        let cos = r.cos.to_vec2::<f32>().unwrap();
        assert!(cos[0].iter().all(|&c| c == 1.0));
        // Token 1 = (t 0, h 0, w 1): only the w part (last 6 columns) rotates.
        assert!(cos[1][..10].iter().all(|&c| c == 1.0));
        assert!((cos[1][10] - 1f32.cos()).abs() < 1e-7 && cos[1][10] == cos[1][11]);
        let x = Tensor::arange(0f32, 16.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 1, 1, 16))
            .unwrap();
        let y = r.apply(&x).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
}
