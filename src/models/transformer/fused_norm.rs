//! LayerNorm (f32, two-pass mean/variance) over rows of `width` values, optionally followed by
//! the interleaved RoPE rotation (diffusers `apply_rotary_emb(use_real_unbind_dim=-1)`), as one
//! differentiable candle op on CPU.
//!
//! It serves the blocks' LayerNorms (`LayerNorm32`) and the per-head QK LayerNorm + RoPE of the
//! attention: there `x` is the projection output `[B, S, H·hd]` read as `B·S·H` rows of `hd`, and
//! row `r` belongs to token `(r / H) mod S`, so no head transpose, slice or concatenation is
//! needed. The backward recomputes each row's mean and 1/σ from `x` (nothing but the inputs is
//! kept alive), rotates the incoming gradient back, and returns
//! `dx = (g − mean(g) − n·mean(g∘n)) / σ` with `g = dz∘w`, `n` the normalised row and `dz` the
//! gradient before the rotation; `dw = Σ dz∘n`, `db = Σ dz` are summed over fixed row chunks in
//! a fixed order, so the gradients are bitwise reproducible run to run.

use crate::util::cpu::{f32_slice, f32_vec};
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Storage, Tensor};
use rayon::prelude::*;

/// The op's name in errors.
const OP: &str = "layer norm";
/// Rows per parallel work item (and per partial sum of `dw`, `db`).
const ROW_CHUNK: usize = 64;

/// The RoPE rotation of the video rows: the grid's cos/sin tables (f32, contiguous,
/// `[≥ len, width]`), shared with `RopeTables` (no copy per call).
pub struct Rotation {
    pub cos: Tensor,
    pub sin: Tensor,
    /// First video token and video token count (table row = token − start).
    pub start: usize,
    pub len: usize,
    /// Tokens per sequence and rows per token (heads).
    pub seq: usize,
    pub heads: usize,
}

/// A [`Rotation`] with its tables' f32 data in hand.
struct Tables<'a> {
    rot: &'a Rotation,
    cos: &'a [f32],
    sin: &'a [f32],
}

impl Tables<'_> {
    /// The (cos, sin) table rows of row `r`, if its token is a video token.
    fn rows(&self, r: usize, width: usize) -> Option<(&[f32], &[f32])> {
        let rot = self.rot;
        let tok = (r / rot.heads) % rot.seq;
        (tok >= rot.start && tok < rot.start + rot.len).then(|| {
            let at = (tok - rot.start) * width;
            (&self.cos[at..at + width], &self.sin[at..at + width])
        })
    }
}

/// Runs `f` with the rotation's tables read in place (None without a rotation).
fn with_tables<R>(
    rot: Option<&Rotation>,
    f: impl FnOnce(Option<&Tables>) -> R,
) -> candle_core::Result<R> {
    let Some(rot) = rot else {
        return Ok(f(None));
    };
    let (cs, cl) = rot.cos.storage_and_layout();
    let (ss, sl) = rot.sin.storage_and_layout();
    match (&*cs, &*ss) {
        (Storage::Cpu(c), Storage::Cpu(s)) => {
            let t = Tables {
                rot,
                cos: f32_slice(c, cl, OP, "rope cos table")?,
                sin: f32_slice(s, sl, OP, "rope sin table")?,
            };
            Ok(f(Some(&t)))
        }
        _ => candle_core::bail!("{OP}: rope tables on the CPU expected"),
    }
}

/// LayerNorm (+ RoPE); see the module docs.
pub struct NormRope {
    width: usize,
    eps: f32,
    rot: Option<Rotation>,
}

/// (mean, 1/σ) of one row. A variance that overflows f32 gives 1/σ = NaN, so the row turns to
/// NaN and the pipeline's finiteness checks name the stage (torch would return the bias:
/// 1/σ = 0, silently).
#[inline]
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let inv_n = 1.0 / x.len() as f32;
    let mean = x.iter().sum::<f32>() * inv_n;
    let var = x.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() * inv_n;
    if var.is_finite() {
        (mean, 1.0 / (var + eps).sqrt())
    } else {
        (mean, f32::NAN)
    }
}

impl NormRope {
    pub fn new(width: usize, eps: f64, rot: Option<Rotation>) -> Self {
        Self {
            width,
            eps: eps as f32,
            rot,
        }
    }
}

impl CustomOp3 for NormRope {
    fn name(&self) -> &'static str {
        "videovla-layer-norm-rope"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.width;
        let (x, w, bias) = (
            f32_slice(s1, l1, OP, "input")?,
            f32_slice(s2, l2, OP, "weight")?,
            f32_slice(s3, l3, OP, "bias")?,
        );
        if w.len() != d || bias.len() != d || !x.len().is_multiple_of(d) {
            candle_core::bail!(
                "layer norm: input {:?} with weight {:?} and bias {:?} for rows of {d}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let mut out = vec![0f32; x.len()];
        with_tables(self.rot.as_ref(), |tabs| {
            out.par_chunks_mut(d * ROW_CHUNK)
                .zip(x.par_chunks(d * ROW_CHUNK))
                .enumerate()
                .for_each(|(c, (oc, xc))| {
                    for (i, (o, xr)) in oc.chunks_exact_mut(d).zip(xc.chunks_exact(d)).enumerate() {
                        let (mean, rstd) = moments(xr, self.eps);
                        for ((y, &v), (&g, &be)) in o.iter_mut().zip(xr).zip(w.iter().zip(bias)) {
                            *y = (v - mean) * rstd * g + be;
                        }
                        if let Some((cos, sin)) = tabs.and_then(|t| t.rows(c * ROW_CHUNK + i, d)) {
                            for j in (0..d).step_by(2) {
                                let (a, b) = (o[j], o[j + 1]);
                                o[j] = a * cos[j] + -b * sin[j];
                                o[j + 1] = b * cos[j + 1] + a * sin[j + 1];
                            }
                        }
                    }
                })
        })?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.width;
        let (xs, ws) = (f32_vec(x)?, f32_vec(w)?);
        let gs = f32_vec(dy)?;
        let mut dx = vec![0f32; xs.len()];
        let partials: Vec<(Vec<f64>, Vec<f64>)> = with_tables(self.rot.as_ref(), |tabs| {
            dx.par_chunks_mut(d * ROW_CHUNK)
                .zip(
                    xs.par_chunks(d * ROW_CHUNK)
                        .zip(gs.par_chunks(d * ROW_CHUNK)),
                )
                .enumerate()
                .map(|(c, (dxc, (xc, gc)))| {
                    // f64 sums: the bias gradient of the QK norms nearly cancels over rows.
                    let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
                    let (mut dz, mut nrow) = (vec![0f32; d], vec![0f32; d]);
                    let rows = dxc
                        .chunks_exact_mut(d)
                        .zip(xc.chunks_exact(d).zip(gc.chunks_exact(d)));
                    for (i, (dxr, (xr, gr))) in rows.enumerate() {
                        let (mean, rstd) = moments(xr, self.eps);
                        dz.copy_from_slice(gr);
                        if let Some((cos, sin)) = tabs.and_then(|t| t.rows(c * ROW_CHUNK + i, d)) {
                            // The transpose of the forward's 2×2 rotation per pair.
                            for j in (0..d).step_by(2) {
                                let (ga, gb) = (gr[j], gr[j + 1]);
                                dz[j] = ga * cos[j] + gb * sin[j + 1];
                                dz[j + 1] = -ga * sin[j] + gb * cos[j + 1];
                            }
                        }
                        let (mut mg, mut mgn) = (0f64, 0f64);
                        for j in 0..d {
                            let n = (xr[j] - mean) * rstd;
                            nrow[j] = n;
                            dw[j] += f64::from(dz[j] * n);
                            db[j] += f64::from(dz[j]);
                            let g = dz[j] * ws[j];
                            dz[j] = g;
                            mg += f64::from(g);
                            mgn += f64::from(g * n);
                        }
                        let (mg, mgn) = ((mg / d as f64) as f32, (mgn / d as f64) as f32);
                        for j in 0..d {
                            dxr[j] = rstd * (dz[j] - mg - nrow[j] * mgn);
                        }
                    }
                    (dw, db)
                })
                .collect()
        })?;
        let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
        for (pw, pb) in &partials {
            dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
            db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
        }
        let narrow = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        let (dw, db) = (narrow(dw), narrow(db));
        let dev = x.device();
        let dx = Tensor::from_vec(dx, x.shape(), dev)?;
        let grad = |g: Vec<f32>, like: &Tensor| -> candle_core::Result<Option<Tensor>> {
            if !like.track_op() {
                return Ok(None);
            }
            Ok(Some(
                Tensor::from_vec(g, like.shape(), dev)?.to_dtype(like.dtype())?,
            ))
        };
        Ok((Some(dx.to_dtype(x.dtype())?), grad(dw, w)?, grad(db, bias)?))
    }
}

/// LayerNorm of the last dim of `x` (f32, any shape) with f32 `weight`, `bias` `[width]`,
/// optionally rotated by `rot`; returns f32 of `x`'s shape. CPU only.
pub fn norm_rope(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    width: usize,
    eps: f64,
    rot: Option<Rotation>,
) -> candle_core::Result<Tensor> {
    let f = |t: &Tensor| t.to_dtype(DType::F32)?.contiguous();
    f(x)?.apply_op3(&f(weight)?, &f(bias)?, NormRope::new(width, eps, rot))
}

/// The [`Rotation`] of rows of `heads` per token for tables `cos`/`sin` `[≥ len, width]` (f32
/// contiguous tables, as `RopeTables` holds them, are shared, not copied).
pub fn rotation(
    cos: &Tensor,
    sin: &Tensor,
    (start, len): (usize, usize),
    (seq, heads): (usize, usize),
) -> candle_core::Result<Rotation> {
    let f = |t: &Tensor| t.to_dtype(DType::F32)?.contiguous();
    Ok(Rotation {
        cos: f(cos)?,
        sin: f(sin)?,
        start,
        len,
        seq,
        heads,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::rel_l2;
    use candle_core::{Device, Var};

    #[test]
    fn layer_norm_forward_and_gradients_match_candle_ops() {
        // An odd width and more rows than one chunk (partial sums of dw, db over 3 chunks).
        let dev = Device::Cpu;
        let (rows, d) = (2 * ROW_CHUNK + 5, 37);
        let var = |t: Tensor| Var::from_tensor(&t).unwrap();
        let x = var(Tensor::randn(0.5f32, 2.0, (rows, 3, d), &dev).unwrap());
        let w = var(Tensor::randn(1f32, 0.3, d, &dev).unwrap());
        let b = var(Tensor::randn(0f32, 0.3, d, &dev).unwrap());
        let up = Tensor::randn(0f32, 1.0, x.dims(), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            (y, g)
        };
        let (yw, gw) =
            run(
                candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5)
                    .unwrap(),
            );
        let (yg, gg) =
            run(norm_rope(x.as_tensor(), w.as_tensor(), b.as_tensor(), d, 1e-5, None).unwrap());
        let e = rel_l2(&yg, &yw);
        assert!(e <= 1e-6, "forward rel-L2 {e}");
        for (name, t) in [("x", &x), ("weight", &w), ("bias", &b)] {
            let e = rel_l2(
                gg.get(t.as_tensor()).unwrap(),
                gw.get(t.as_tensor()).unwrap(),
            );
            assert!(e <= 1e-6, "d{name} rel-L2 {e}");
        }
    }

    #[test]
    fn an_overflowing_variance_is_nan_not_silent_zeros() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[1e30f32, -1e30, 3e29, 0.0], [1.0, 2.0, 3.0, 4.0]], &dev).unwrap();
        let (w, b) = (
            Tensor::ones(4, DType::F32, &dev).unwrap(),
            Tensor::zeros(4, DType::F32, &dev).unwrap(),
        );
        let y = norm_rope(&x, &w, &b, 4, 1e-5, None)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(y[0].iter().all(|v| v.is_nan()), "{:?}", y[0]);
        assert!(y[1].iter().all(|v| v.is_finite()), "{:?}", y[1]);
    }

    #[test]
    fn gradients_are_reproducible_and_frozen_params_get_none() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (300, 16), &dev).unwrap()).unwrap();
        let (w, b) = (
            Tensor::ones(16, DType::F32, &dev).unwrap(),
            Tensor::zeros(16, DType::F32, &dev).unwrap(),
        );
        let up = Tensor::randn(0f32, 1.0, (300, 16), &dev).unwrap();
        let grad = || {
            let y = norm_rope(x.as_tensor(), &w, &b, 16, 1e-6, None).unwrap();
            let g = (y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(g.get(&w).is_none() && g.get(&b).is_none());
            g.get(x.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(grad(), grad());
    }
}
