//! 3D sin-cos absolute positional embedding of CogVideoX-2B (diffusers `get_3d_sincos_pos_embed`
//! via `CogVideoXPatchEmbed._get_positional_embeddings`), computed in f64 as upstream.

use super::config::TransformerConfig;
use super::grid_cache::Grid;
use crate::Result;
use candle_core::{Device, Tensor};

/// `get_1d_sincos_pos_embed_from_grid(dim, pos)`: `[sin(pos * w) | cos(pos * w)]`, w_j = 10000^(-j / (dim/2)).
fn sincos_1d(dim: usize, pos: f64, out: &mut Vec<f64>) {
    let half = dim / 2;
    let omega: Vec<f64> = (0..half)
        .map(|j| 1.0 / 10000f64.powf(j as f64 / half as f64))
        .collect();
    out.extend(omega.iter().map(|w| (pos * w).sin()));
    out.extend(omega.iter().map(|w| (pos * w).cos()));
}

/// `[1, max_text_seq_length + frames*h*w, D]` (f32) with zero text rows for `grid` = (frames, h,
/// w) in patches; per video token `[temporal (D/4) | spatial w (3D/8) | spatial h (3D/8)]`.
/// Positions depend only on the grid, so any grid is exact (diffusers recomputes the table
/// whenever the input differs from `sample_height/width/frames`).
pub fn sincos_pos_embed_3d(cfg: &TransformerConfig, grid: Grid, device: &Device) -> Result<Tensor> {
    let (frames, gh, gw) = grid;
    let d = cfg.inner_dim();
    let (ds, dt) = (3 * d / 4, d / 4);
    let l = cfg.max_text_seq_length;
    let mut v: Vec<f64> = vec![0.0; l * d];
    v.reserve(frames * gh * gw * d);
    // Upstream grids are f32 tensors divided by the interpolation scales.
    let s_scale = cfg.spatial_interpolation_scale as f32;
    let t_scale = cfg.temporal_interpolation_scale as f32;
    for t in 0..frames {
        for y in 0..gh {
            for x in 0..gw {
                sincos_1d(dt, (t as f32 / t_scale) as f64, &mut v);
                sincos_1d(ds / 2, (x as f32 / s_scale) as f64, &mut v);
                sincos_1d(ds / 2, (y as f32 / s_scale) as f64, &mut v);
            }
        }
    }
    let v: Vec<f32> = v.into_iter().map(|x| x as f32).collect();
    Ok(Tensor::from_vec(v, (1, l + frames * gh * gw, d), device)?)
}
