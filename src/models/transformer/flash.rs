//! Flash-style scaled dot-product attention on CPU as a differentiable candle op.
//!
//! Forward: tiles over `(batch, head, query tile)` spread over rayon's pool. Each tile computes
//! `Q_t·Kᵀ·scale` with one `gemm` into a per-thread scratch buffer (reused across calls: no fresh
//! pages), the row softmax with the vectorised `exp` of [`super::activation`] and f32 sums,
//! `P·V` with a second `gemm` straight into the `[B, S, H·hd]` output, then scales each row by
//! 1/Σ. Every query row's keys fit one scratch row (S = 17 776 at the 5B size: 64 rows × 71 KB),
//! so the softmax is exact two-pass rather than online rescaling across key tiles. The op keeps
//! each row's max and 1/Σ (`2·B·H·S` floats) for the backward: unlike a log-sum-exp, they
//! rebuild P without the f32 rounding of `max + ln Σ` (which grows with the score range).
//!
//! Backward (the FlashAttention-2 recurrences): per `(batch, head)`, for each query tile it
//! recomputes `P = exp(Q_t·Kᵀ·scale − max) / Σ` from the saved row max and 1/Σ, then
//! `dV += Pᵀ·dO_t`, `dP = dO_t·Vᵀ`, `dS = P ∘ (dP − rowsum(P ∘ dP))`, `dQ_t = scale·dS·K` and
//! `dK += scale·dSᵀ·Q_t`. No `[B, H, S, S]` tensor exists in either direction; the per-head
//! order of the accumulation is fixed, so gradients are bitwise reproducible run to run.
//!
//! The causal mode (text and video queries cannot see the action keys, block.rs `CausalMask`)
//! is a key limit per query tile instead of an additive −∞ mask: `exp(−∞) = 0`, so skipping
//! those keys is the same softmax and the same gradient.

use super::activation::exp_sub_slice;
use crate::util::cpu::f32_slice;
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;
use std::sync::Mutex;

/// The op's name in errors.
const OP: &str = "fused attention";
/// Query rows per work item.
const QUERY_TILE: usize = 64;

thread_local! {
    /// Per-thread score tiles (forward: one; backward: P and dP), reused across calls.
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// A raw output pointer shared by parallel work items; each writes disjoint elements.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: work items write disjoint (row, head) ranges of a buffer that outlives the loop.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The pointer (a method, so closures capture the whole `Send` wrapper, not the field).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// A query tile: rows `r0..r0 + n` of one (batch, head), which see keys `0..keys`.
#[derive(Clone, Copy)]
struct Tile {
    r0: usize,
    n: usize,
    keys: usize,
}

/// The query tiles of one (batch, head); tiles never straddle `limit`.
fn tiles(s: usize, limit: usize) -> Vec<Tile> {
    let mut out = Vec::new();
    for (lo, hi, keys) in [(0, limit, limit), (limit, s, s)] {
        let mut r0 = lo;
        while r0 < hi {
            let n = QUERY_TILE.min(hi - r0);
            out.push(Tile { r0, n, keys });
            r0 += n;
        }
    }
    out
}

/// `dst = alpha·dst + beta·lhs·rhs` (dst m×n, lhs m×k, rhs k×n; strides as (column, row)),
/// single-threaded: the callers parallelise over tiles.
///
/// # Safety
/// Every pointer with its strides must address `m×n`, `m×k` and `k×n` valid elements, and
/// `dst` must not be written concurrently.
#[allow(clippy::too_many_arguments)]
unsafe fn mm(
    (m, n, k): (usize, usize, usize),
    dst: (*mut f32, isize, isize),
    read_dst: bool,
    lhs: (*const f32, isize, isize),
    rhs: (*const f32, isize, isize),
    alpha: f32,
    beta: f32,
) {
    gemm::gemm(
        m,
        n,
        k,
        dst.0,
        dst.1,
        dst.2,
        read_dst,
        lhs.0,
        lhs.1,
        lhs.2,
        rhs.0,
        rhs.1,
        rhs.2,
        alpha,
        beta,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// The f32 data of a contiguous CPU tensor.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (st, l) = t.storage_and_layout();
    match &*st {
        candle_core::Storage::Cpu(s) => Ok(f(f32_slice(s, l, OP, "tensor")?)),
        _ => candle_core::bail!("fused attention: CPU tensor expected"),
    }
}

/// `softmax(q·kᵀ·scale)·v` per head; see the module docs.
pub struct FlashAttention {
    scale: f32,
    /// Query rows `< limit` see only keys `< limit`; `None` = every row sees every key.
    limit: Option<usize>,
    /// Row (max, 1/Σ) `[B, H, S, 2]` of the scaled scores, written by the forward.
    stats: Mutex<Vec<f32>>,
}

impl FlashAttention {
    fn new(scale: f64, limit: Option<usize>) -> Self {
        Self {
            scale: scale as f32,
            limit,
            stats: Mutex::new(Vec::new()),
        }
    }
}

impl CustomOp3 for FlashAttention {
    fn name(&self) -> &'static str {
        "videovla-flash-attention"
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
        let (b, s, h, hd) = l1.shape().dims4()?;
        if l2.shape() != l1.shape() || l3.shape() != l1.shape() {
            candle_core::bail!(
                "fused attention: q {:?}, k {:?}, v {:?} must match",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let (qs, ks, vs) = (
            f32_slice(s1, l1, OP, "q")?,
            f32_slice(s2, l2, OP, "k")?,
            f32_slice(s3, l3, OP, "v")?,
        );
        let limit = self.limit.unwrap_or(s).min(s);
        let row = (h * hd) as isize;
        let mut out = vec![0f32; b * s * h * hd];
        let mut stats = vec![0f32; 2 * b * h * s];
        let (dst, stats_dst) = (OutPtr(out.as_mut_ptr()), OutPtr(stats.as_mut_ptr()));
        let work: Vec<(usize, usize, Tile)> = (0..b * h)
            .flat_map(|bh| {
                tiles(s, limit)
                    .into_iter()
                    .map(move |t| (bh / h, bh % h, t))
            })
            .collect();
        let scale = self.scale;
        work.par_iter().for_each(|&(bi, hi, t)| {
            SCRATCH.with(|sc| {
                let sc = &mut sc.borrow_mut().0;
                if sc.len() < t.n * t.keys {
                    sc.resize(t.n * t.keys, 0.0);
                }
                let scores = &mut sc[..t.n * t.keys];
                let head = hi * hd;
                let qp = qs[(bi * s + t.r0) * h * hd + head..].as_ptr();
                let kp = ks[bi * s * h * hd + head..].as_ptr();
                let vp = vs[bi * s * h * hd + head..].as_ptr();
                // SAFETY: every pointer/stride pair addresses elements inside its buffer: rows
                // r0..r0+n (< s) and keys 0..keys (≤ s) of batch bi, head hi; `scores` is
                // n × keys row-major; this tile alone writes these output rows of head hi.
                unsafe {
                    // scores = scale · Q_t·Kᵀ
                    mm(
                        (t.n, t.keys, hd),
                        (scores.as_mut_ptr(), 1, t.keys as isize),
                        false,
                        (qp, 1, row),
                        (kp, row, 1),
                        0.0,
                        scale,
                    );
                    let mut inv = [0f32; QUERY_TILE];
                    let st = stats_dst.get().add(2 * ((bi * h + hi) * s + t.r0));
                    for (i, sr) in scores.chunks_exact_mut(t.keys).enumerate() {
                        let max = sr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                        let sum = exp_sub_slice(sr, max);
                        inv[i] = 1.0 / sum;
                        *st.add(2 * i) = max;
                        *st.add(2 * i + 1) = inv[i];
                    }
                    let op = dst.get().add((bi * s + t.r0) * h * hd + head);
                    // out_t = P·V, then each row scaled by 1/Σ.
                    mm(
                        (t.n, hd, t.keys),
                        (op, 1, row),
                        false,
                        (scores.as_ptr(), 1, t.keys as isize),
                        (vp, 1, row),
                        0.0,
                        1.0,
                    );
                    for (i, &iv) in inv.iter().enumerate().take(t.n) {
                        let orow = std::slice::from_raw_parts_mut(op.add(i * h * hd), hd);
                        orow.iter_mut().for_each(|o| *o *= iv);
                    }
                }
            })
        });
        *self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("softmax stats lock".into()))? = stats;
        Ok((CpuStorage::F32(out), Shape::from((b, s, h * hd))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _out: &Tensor,
        dout: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, s, h, hd) = q.dims4()?;
        let dout = dout.to_dtype(candle_core::DType::F32)?.contiguous()?;
        let stats = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("softmax stats lock".into()))?;
        if stats.len() != 2 * b * h * s {
            candle_core::bail!("fused attention: backward before forward");
        }
        let limit = self.limit.unwrap_or(s).min(s);
        let row = h * hd;
        let n = b * s * row;
        let (mut dq, mut dk, mut dv) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let ptrs = (
            OutPtr(dq.as_mut_ptr()),
            OutPtr(dk.as_mut_ptr()),
            OutPtr(dv.as_mut_ptr()),
        );
        let scale = self.scale;
        with_f32(q, |qs| {
            with_f32(k, |ks| {
                with_f32(v, |vs| {
                    with_f32(&dout, |gs| {
                        (0..b * h).into_par_iter().for_each(|bh| {
                            let (bi, hi) = (bh / h, bh % h);
                            let base = bi * s * row + hi * hd;
                            let stats = &stats[2 * bh * s..2 * (bh + 1) * s];
                            SCRATCH.with(|sc| {
                                let (p, dp) = &mut *sc.borrow_mut();
                                for t in tiles(s, limit) {
                                    backward_tile(
                                        t,
                                        (hd, row, scale),
                                        (&qs[base..], &ks[base..], &vs[base..], &gs[base..]),
                                        &stats[2 * t.r0..],
                                        (p, dp),
                                        // SAFETY: this (batch, head) alone writes its
                                        // columns of dq, dk, dv.
                                        unsafe {
                                            (
                                                ptrs.0.get().add(base),
                                                ptrs.1.get().add(base),
                                                ptrs.2.get().add(base),
                                            )
                                        },
                                    );
                                }
                            })
                        })
                    })
                })
            })
        })????;
        let dev = q.device();
        let t = |g: Vec<f32>| Tensor::from_vec(g, (b, s, h, hd), dev);
        Ok((Some(t(dq)?), Some(t(dk)?), Some(t(dv)?)))
    }
}

/// The backward of one query tile of one (batch, head); see the module docs. Slices and
/// pointers start at the head's first column of row 0; rows are `row` floats apart.
#[allow(clippy::type_complexity)]
fn backward_tile(
    t: Tile,
    (hd, row, scale): (usize, usize, f32),
    (q, k, v, g): (&[f32], &[f32], &[f32], &[f32]),
    stats: &[f32],
    (p, dp): (&mut Vec<f32>, &mut Vec<f32>),
    (dq, dk, dv): (*mut f32, *mut f32, *mut f32),
) {
    let (n, keys) = (t.n, t.keys);
    for buf in [&mut *p, &mut *dp] {
        if buf.len() < n * keys {
            buf.resize(n * keys, 0.0);
        }
    }
    let (p, dp) = (&mut p[..n * keys], &mut dp[..n * keys]);
    let rs = row as isize;
    let kst = keys as isize;
    let (qt, gt) = (q[t.r0 * row..].as_ptr(), g[t.r0 * row..].as_ptr());
    // SAFETY: rows r0..r0+n and keys 0..keys of this head lie inside q, k, v, g and the
    // gradient buffers (the caller's slices start at the head's row 0); p, dp are n × keys.
    unsafe {
        // P = exp(scale · Q_t·Kᵀ − max) / Σ
        mm(
            (n, keys, hd),
            (p.as_mut_ptr(), 1, kst),
            false,
            (qt, 1, rs),
            (k.as_ptr(), rs, 1),
            0.0,
            scale,
        );
        for (i, pr) in p.chunks_exact_mut(keys).enumerate() {
            exp_sub_slice(pr, stats[2 * i]);
            let inv = stats[2 * i + 1];
            pr.iter_mut().for_each(|p| *p *= inv);
        }
        // dV[0..keys] += Pᵀ·dO_t
        mm(
            (keys, hd, n),
            (dv, 1, rs),
            true,
            (p.as_ptr(), kst, 1),
            (gt, 1, rs),
            1.0,
            1.0,
        );
        // dP = dO_t·Vᵀ
        mm(
            (n, keys, hd),
            (dp.as_mut_ptr(), 1, kst),
            false,
            (gt, 1, rs),
            (v.as_ptr(), rs, 1),
            0.0,
            1.0,
        );
        // dS = P ∘ (dP − rowsum(P ∘ dP)), in place of dP (the softmax backward; the row sum
        // over P and dP in f64 is more accurate than FlashAttention's rowsum(dO ∘ O)).
        for (dr, pr) in dp.chunks_exact_mut(keys).zip(p.chunks_exact(keys)) {
            let d: f64 = dr.iter().zip(pr).map(|(&g, &pv)| f64::from(g * pv)).sum();
            let d = d as f32;
            dr.iter_mut()
                .zip(pr)
                .for_each(|(x, &pv)| *x = pv * (*x - d));
        }
        // dQ_t = scale · dS·K
        mm(
            (n, hd, keys),
            (dq.add(t.r0 * row), 1, rs),
            false,
            (dp.as_ptr(), 1, kst),
            (k.as_ptr(), 1, rs),
            0.0,
            scale,
        );
        // dK[0..keys] += scale · dSᵀ·Q_t
        mm(
            (keys, hd, n),
            (dk, 1, rs),
            true,
            (dp.as_ptr(), kst, 1),
            (qt, 1, rs),
            1.0,
            scale,
        );
    }
}

/// Scaled dot-product attention over heads, f32 on CPU, differentiable.
///
/// `q`, `k`, `v` `[B, S, heads, hd]` f32 (made contiguous here); returns `[B, S, heads·hd]` =
/// `softmax(q·kᵀ·scale)·v` per head. `limit` = Some(r): query rows `< r` see only keys `< r`
/// (the causal mode's hidden action keys); rows `≥ r` see every key.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    limit: Option<usize>,
) -> candle_core::Result<Tensor> {
    let f = |t: &Tensor| t.to_dtype(candle_core::DType::F32)?.contiguous();
    f(q)?.apply_op3(&f(k)?, &f(v)?, FlashAttention::new(scale, limit))
}
