//! Fused CPU attention for the DiT block (`CogVideoXAttnProcessor2_0` on `[text | video | action]`).
//!
//! The candle path (block.rs) splits heads with a transposed copy, runs the QK LayerNorm, slices
//! and concatenates around RoPE, materialises `[B, H, chunk, S]` f32 scores, runs a separate
//! softmax and a second matmul, then transposes back: six full copies of Q/K plus the scores, and
//! glibc `expf` per score. Here, on CPU tensors that track no gradient:
//!
//! - [`qk_norm_rope`]: one pass per `(token, head)` row, reading the projection output in its
//!   `[B, S, H·hd]` layout: LayerNorm (f32, two-pass mean/variance) and, on video rows, the
//!   interleaved RoPE rotation (diffusers `apply_rotary_emb(use_real_unbind_dim=-1)`), written
//!   as `[B, S, H, hd]` f32 — no transposes, no cat.
//! - [`attention`]: flash-style tiling over `(batch, head, query tile)` spread over rayon's pool.
//!   Each tile computes `Q_t·Kᵀ·scale` with one `gemm` call into a per-thread scratch buffer
//!   (reused across calls: no fresh pages), the row softmax with a vectorised `exp`
//!   ([`super::activation`]) and f32 sums, `P·V` with a second `gemm` straight into the
//!   `[B, S, H·hd]` output, then scales each row by 1/Σ. Every query row's keys fit one scratch
//!   row (S = 17 776 at the 5B size: 64 rows × 71 KB), so the softmax is exact two-pass rather
//!   than online rescaling across key tiles.
//! - The causal mode (text and video queries cannot see the action keys, block.rs
//!   `CausalMask`) is a key limit per query tile instead of an additive −∞ mask:
//!   `exp(−∞) = 0`, so skipping those keys is the same softmax.
//!
//! Other devices, and tensors that need gradients (training), keep the candle path; [`set_fused`]
//! (or `VIDEOVLA_FUSED_KERNELS=0`) turns the fused kernels off process-wide, e.g. to compare.

use super::activation::exp_sub_slice;
pub use super::fused::{fused_enabled, set_fused, FUSED_ENV};
use super::rope::RopeTables;
use candle_core::{DType, Device, Storage, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;

/// Query rows per attention work item.
const QUERY_TILE: usize = 64;
thread_local! {
    /// Per-thread score tile, reused across tiles and calls (no fresh pages per call).
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on the f32 data of a contiguous CPU tensor.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (st, l) = t.storage_and_layout();
    let off = l.contiguous_offsets().ok_or_else(|| {
        candle_core::Error::Msg("fused attention: contiguous tensor expected".into())
    })?;
    match &*st {
        Storage::Cpu(s) => Ok(f(&s.as_slice::<f32>()?[off.0..off.1])),
        _ => candle_core::bail!("fused attention: CPU tensor expected"),
    }
}

fn to_f32_contiguous(t: &Tensor) -> candle_core::Result<Tensor> {
    t.to_dtype(DType::F32)?.contiguous()
}

/// A raw output pointer shared by the parallel tiles; each tile writes disjoint elements.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tiles write disjoint (row, head) ranges of one buffer that outlives the parallel loop.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The pointer (a method, so closures capture the whole `Send` wrapper, not the field).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// QK LayerNorm (+ RoPE on the video rows) of a projection output.
///
/// `x` `[B, S, heads·hd]` (any float dtype), `weight`/`bias` `[hd]` f32; `rope`: the tables and
/// the first video row and video row count (the video slice `[start, start + len)` gets table
/// rows `0..len`). Returns `[B, S, heads, hd]` f32; with `round_to` = Some(bf16/f16) the values
/// are rounded through that dtype, as the candle path casts Q/K back to the model dtype.
#[allow(clippy::too_many_arguments)]
pub fn qk_norm_rope(
    x: &Tensor,
    heads: usize,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    rope: Option<(&RopeTables, usize, usize)>,
    round_to: Option<DType>,
) -> candle_core::Result<Tensor> {
    let (b, s, d) = x.dims3()?;
    let hd = d / heads;
    if hd * heads != d || !hd.is_multiple_of(2) {
        candle_core::bail!("qk_norm_rope: width {d} is not heads {heads} x an even head dim");
    }
    let x = to_f32_contiguous(x)?;
    let (w, bi) = (weight.to_vec1::<f32>()?, bias.to_vec1::<f32>()?);
    if w.len() != hd || bi.len() != hd {
        candle_core::bail!("qk_norm_rope: norm params of {} for head dim {hd}", w.len());
    }
    let tables = match rope {
        Some((r, start, len)) => {
            if r.len() < len || r.cos.dim(1)? != hd {
                candle_core::bail!(
                    "qk_norm_rope: rope tables {:?} for {len} video rows of head dim {hd}",
                    r.cos.dims()
                );
            }
            Some((
                to_f32_contiguous(&r.cos.narrow(0, 0, len)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
                to_f32_contiguous(&r.sin.narrow(0, 0, len)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
                start,
                len,
            ))
        }
        None => None,
    };
    let inv_n = 1.0 / hd as f32;
    let eps = eps as f32;
    let mut out = vec![0f32; b * s * d];
    with_f32(&x, |src| {
        out.par_chunks_mut(d)
            .zip(src.par_chunks(d))
            .enumerate()
            .for_each(|(row, (o, xr))| {
                let tok = row % s;
                let rot = tables.as_ref().and_then(|(c, sn, start, len)| {
                    (tok >= *start && tok < start + len).then(|| {
                        let r = (tok - start) * hd;
                        (&c[r..r + hd], &sn[r..r + hd])
                    })
                });
                for (oh, xh) in o.chunks_exact_mut(hd).zip(xr.chunks_exact(hd)) {
                    let mean = xh.iter().sum::<f32>() * inv_n;
                    let var = xh.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() * inv_n;
                    let rstd = 1.0 / (var + eps).sqrt();
                    for ((y, &v), (&g, &be)) in oh.iter_mut().zip(xh).zip(w.iter().zip(&bi)) {
                        *y = (v - mean) * rstd * g + be;
                    }
                    if let Some((c, sn)) = rot {
                        for i in (0..hd).step_by(2) {
                            let (a, bb) = (oh[i], oh[i + 1]);
                            oh[i] = a * c[i] + -bb * sn[i];
                            oh[i + 1] = bb * c[i + 1] + a * sn[i + 1];
                        }
                    }
                }
            })
    })?;
    let t = Tensor::from_vec(out, (b, s, heads, hd), &Device::Cpu)?;
    match round_to {
        Some(dt) if dt != DType::F32 => t.to_dtype(dt)?.to_dtype(DType::F32),
        _ => Ok(t),
    }
}

/// Scaled dot-product attention over heads, f32 on CPU.
///
/// `q`, `k`, `v` `[B, S, heads, hd]` (contiguous after an f32 cast); returns `[B, S, heads·hd]`
/// f32 = `softmax(q·kᵀ·scale)·v` per head. `limit` = Some(r): query rows `< r` see only keys
/// `< r` (the causal mode's hidden action keys); rows `≥ r` see every key.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    limit: Option<usize>,
) -> candle_core::Result<Tensor> {
    let (b, s, h, hd) = q.dims4()?;
    if k.dims() != q.dims() || v.dims() != q.dims() {
        candle_core::bail!(
            "fused attention: q {:?}, k {:?}, v {:?} must match",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    let limit = limit.unwrap_or(s).min(s);
    let (q, k, v) = (
        to_f32_contiguous(q)?,
        to_f32_contiguous(k)?,
        to_f32_contiguous(v)?,
    );
    // Tiles: (batch, head, first row, rows, visible keys); tiles never straddle `limit`.
    let mut tiles = Vec::new();
    for bi in 0..b {
        for hi in 0..h {
            for (lo, hi_row, keys) in [(0, limit, limit), (limit, s, s)] {
                let mut r = lo;
                while r < hi_row {
                    let n = QUERY_TILE.min(hi_row - r);
                    tiles.push((bi, hi, r, n, keys));
                    r += n;
                }
            }
        }
    }
    let row = (h * hd) as isize;
    let mut out = vec![0f32; b * s * h * hd];
    let dst = OutPtr(out.as_mut_ptr());
    with_f32(&q, |qs| {
        with_f32(&k, |ks| {
            with_f32(&v, |vs| {
                tiles.par_iter().for_each(|&(bi, hi, r0, n, keys)| {
                    SCRATCH.with(|sc| {
                        let mut sc = sc.borrow_mut();
                        if sc.len() < n * keys {
                            sc.resize(n * keys, 0.0);
                        }
                        let scores = &mut sc[..n * keys];
                        let head = hi * hd;
                        let qp = qs[(bi * s + r0) * h * hd + head..].as_ptr();
                        let kp = ks[bi * s * h * hd + head..].as_ptr();
                        let vp = vs[bi * s * h * hd + head..].as_ptr();
                        // SAFETY: every pointer/stride pair addresses elements inside its
                        // buffer: rows r0..r0+n (< s) and keys 0..keys (≤ s) of batch bi, head
                        // hi; `scores` is n x keys row-major.
                        unsafe {
                            // scores[i, j] = scale · Σ_d q[r0+i, d] k[j, d]
                            gemm::gemm(
                                n,
                                keys,
                                hd,
                                scores.as_mut_ptr(),
                                1,
                                keys as isize,
                                false,
                                qp,
                                1,
                                row,
                                kp,
                                row,
                                1,
                                0.0,
                                scale as f32,
                                false,
                                false,
                                false,
                                gemm::Parallelism::None,
                            );
                        }
                        let mut inv = [0f32; QUERY_TILE];
                        for (i, sr) in scores.chunks_exact_mut(keys).enumerate() {
                            let max = sr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                            inv[i] = 1.0 / exp_sub_slice(sr, max);
                        }
                        let op = unsafe { dst.get().add((bi * s + r0) * h * hd + head) };
                        // SAFETY: as above; the destination rows r0..r0+n of head hi are
                        // written by this tile only.
                        unsafe {
                            // out[r0+i, head] = Σ_j p[i, j] v[j, head]
                            gemm::gemm(
                                n,
                                hd,
                                keys,
                                op,
                                1,
                                row,
                                false,
                                scores.as_ptr(),
                                1,
                                keys as isize,
                                vp,
                                1,
                                row,
                                0.0,
                                1.0,
                                false,
                                false,
                                false,
                                gemm::Parallelism::None,
                            );
                            for (i, &iv) in inv.iter().enumerate().take(n) {
                                let orow = std::slice::from_raw_parts_mut(op.add(i * h * hd), hd);
                                orow.iter_mut().for_each(|o| *o *= iv);
                            }
                        }
                    })
                })
            })
        })
    })???;
    Tensor::from_vec(out, (b, s, h * hd), &Device::Cpu)
}

/// Whether the fused path applies to these tensors: fused kernels on, CPU, f32/bf16, and no
/// gradient tracking (the custom kernels have no backward).
pub fn usable(ts: &[&Tensor]) -> bool {
    fused_enabled()
        && ts.iter().all(|t| {
            t.device().is_cpu() && !t.track_op() && matches!(t.dtype(), DType::F32 | DType::BF16)
        })
}

/// The attention block after the Q/K/V projections, fused: returns `[B, S, heads·hd]` in the
/// projections' dtype, or None where the candle path must run (see [`usable`]).
///
/// `norm_q`/`norm_k`: (weight, bias, eps) of the per-head LayerNorms; `rope`: tables with the
/// video slice (start, len); `limit`: see [`attention`].
#[allow(clippy::too_many_arguments)]
pub fn fused_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    norm_q: (&Tensor, &Tensor, f64),
    norm_k: (&Tensor, &Tensor, f64),
    rope: Option<(&RopeTables, usize, usize)>,
    limit: Option<usize>,
) -> candle_core::Result<Option<Tensor>> {
    if !usable(&[q, k, v, norm_q.0, norm_k.0]) {
        return Ok(None);
    }
    let dtype = q.dtype();
    let (b, s, d) = q.dims3()?;
    let round = (dtype != DType::F32).then_some(dtype);
    let qn = qk_norm_rope(q, heads, norm_q.0, norm_q.1, norm_q.2, rope, round)?;
    let kn = qk_norm_rope(k, heads, norm_k.0, norm_k.1, norm_k.2, rope, round)?;
    let v = v.reshape((b, s, heads, d / heads))?;
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    Ok(Some(
        attention(&qn, &kn, &v, scale, limit)?.to_dtype(dtype)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::RopeGrid;

    /// The candle reference: the exact op sequence of model.rs `Attention::forward`.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        heads: usize,
        nq: (&Tensor, &Tensor),
        nk: (&Tensor, &Tensor),
        rope: Option<(&RopeTables, usize, usize)>,
        limit: Option<usize>,
    ) -> Tensor {
        let (b, s, d) = q.dims3().unwrap();
        let hd = d / heads;
        let split = |t: &Tensor| {
            t.reshape((b, s, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let ln = |t: &Tensor, (w, bb): (&Tensor, &Tensor)| {
            candle_nn::ops::layer_norm(&t.to_dtype(DType::F32).unwrap(), w, bb, 1e-6).unwrap()
        };
        let mut qh = ln(&split(q), nq);
        let mut kh = ln(&split(k), nk);
        if let Some((r, start, len)) = rope {
            let rot = |t: &Tensor| {
                let parts = [
                    t.narrow(2, 0, start).unwrap(),
                    r.apply(&t.narrow(2, start, len).unwrap().contiguous().unwrap())
                        .unwrap(),
                    t.narrow(2, start + len, s - start - len).unwrap(),
                ];
                Tensor::cat(&parts, 2).unwrap()
            };
            qh = rot(&qh);
            kh = rot(&kh);
        }
        let vh = split(v).to_dtype(DType::F32).unwrap();
        let scale = 1.0 / (hd as f64).sqrt();
        let mut scores = (qh.matmul(&kh.t().unwrap()).unwrap() * scale).unwrap();
        if let Some(lim) = limit {
            let mut m = vec![0f32; s * s];
            for row in m.chunks_mut(s).take(lim) {
                row[lim..].iter_mut().for_each(|c| *c = f32::NEG_INFINITY);
            }
            let m = Tensor::from_vec(m, (s, s), &Device::Cpu).unwrap();
            scores = scores.broadcast_add(&m).unwrap();
        }
        let p = candle_nn::ops::softmax_last_dim(&scores).unwrap();
        p.matmul(&vh)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, s, d))
            .unwrap()
    }

    use crate::test_util::rel_l2;

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = crate::test_util::max_abs_diff(a, b);
        d / b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    fn case(
        b: usize,
        text: usize,
        grid: (usize, usize, usize),
        act: usize,
        heads: usize,
        hd: usize,
        causal: bool,
    ) {
        let dev = Device::Cpu;
        let video = grid.0 * grid.1 * grid.2;
        let s = text + video + act;
        let d = heads * hd;
        let r = |shape: (usize, usize, usize), scale: f64| {
            (Tensor::randn(0f32, 1.0, shape, &dev).unwrap() * scale).unwrap()
        };
        let (q, k, v) = (r((b, s, d), 2.0), r((b, s, d), 2.0), r((b, s, d), 1.0));
        let nq = (
            (Tensor::randn(1f32, 0.3, hd, &dev).unwrap()),
            Tensor::randn(0f32, 0.3, hd, &dev).unwrap(),
        );
        let nk = (
            (Tensor::randn(1f32, 0.3, hd, &dev).unwrap()),
            Tensor::randn(0f32, 0.3, hd, &dev).unwrap(),
        );
        let tables = RopeTables::new(hd, grid, RopeGrid::Integer, (grid.1, grid.2), &dev).unwrap();
        let rope = Some((&tables, text, video));
        let limit = causal.then_some(text + video);
        let want = reference(
            &q,
            &k,
            &v,
            heads,
            (&nq.0, &nq.1),
            (&nk.0, &nk.1),
            rope,
            limit,
        );
        let got = fused_attention(
            &q,
            &k,
            &v,
            heads,
            (&nq.0, &nq.1, 1e-6),
            (&nk.0, &nk.1, 1e-6),
            rope,
            limit,
        )
        .unwrap()
        .unwrap();
        let (e, m) = (rel_l2(&got, &want), max_rel(&got, &want));
        assert!(
            e < 1e-6 && m < 1e-5,
            "b {b} s {s} heads {heads} hd {hd} causal {causal}: rel-L2 {e}, max {m}"
        );
    }

    #[test]
    fn fused_attention_matches_candle_ops() {
        // Odd sizes: tiles of 64 with remainders, text/video/action splits off tile boundaries.
        case(2, 7, (2, 3, 5), 6, 3, 16, false);
        case(2, 7, (2, 3, 5), 6, 3, 16, true);
        case(1, 70, (1, 4, 9), 5, 2, 64, true);
        case(1, 1, (1, 1, 1), 0, 1, 8, false);
        case(3, 13, (3, 5, 7), 6, 2, 32, true);
    }

    #[test]
    fn causal_limit_hides_action_keys() {
        // Queries below the limit must not change when the keys/values past it change.
        let dev = Device::Cpu;
        let (b, s, h, hd, lim) = (1, 40, 2, 8, 33);
        let q = Tensor::randn(0f32, 1.0, (b, s, h, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, s, h, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, s, h, hd), &dev).unwrap();
        let bump = Tensor::cat(
            &[
                &Tensor::zeros((b, lim, h, hd), DType::F32, &dev).unwrap(),
                &Tensor::ones((b, s - lim, h, hd), DType::F32, &dev).unwrap(),
            ],
            1,
        )
        .unwrap();
        let (k2, v2) = ((&k + &bump).unwrap(), (&v + &bump).unwrap());
        let a = attention(&q, &k, &v, 0.3, Some(lim)).unwrap();
        let c = attention(&q, &k2, &v2, 0.3, Some(lim)).unwrap();
        let d = crate::test_util::max_abs_diff(
            &a.narrow(1, 0, lim).unwrap(),
            &c.narrow(1, 0, lim).unwrap(),
        );
        assert_eq!(d, 0.0);
        let d = crate::test_util::max_abs_diff(
            &a.narrow(1, lim, s - lim).unwrap(),
            &c.narrow(1, lim, s - lim).unwrap(),
        );
        assert!(d > 1e-3, "action queries see the action keys");
    }

    #[test]
    fn bf16_inputs_stay_close_and_tracked_inputs_fall_back() {
        let dev = Device::Cpu;
        let (b, s, heads, hd) = (1, 50, 2, 16);
        let d = heads * hd;
        let q = Tensor::randn(0f32, 1.0, (b, s, d), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, s, d), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, s, d), &dev).unwrap();
        let w = Tensor::ones(hd, DType::F32, &dev).unwrap();
        let z = Tensor::zeros(hd, DType::F32, &dev).unwrap();
        let f32_out = fused_attention(
            &q,
            &k,
            &v,
            heads,
            (&w, &z, 1e-6),
            (&w, &z, 1e-6),
            None,
            None,
        )
        .unwrap()
        .unwrap();
        let bf = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
        let bf_out = fused_attention(
            &bf(&q),
            &bf(&k),
            &bf(&v),
            heads,
            (&w, &z, 1e-6),
            (&w, &z, 1e-6),
            None,
            None,
        )
        .unwrap()
        .unwrap();
        assert_eq!(bf_out.dtype(), DType::BF16);
        let e = rel_l2(&bf_out.to_dtype(DType::F32).unwrap(), &f32_out);
        assert!(e < 2e-2, "{e}");
        let var = candle_core::Var::from_tensor(&q).unwrap();
        assert!(fused_attention(
            var.as_tensor(),
            &k,
            &v,
            heads,
            (&w, &z, 1e-6),
            (&w, &z, 1e-6),
            None,
            None
        )
        .unwrap()
        .is_none());
    }
}
