//! Fused CPU attention for the DiT block (`CogVideoXAttnProcessor2_0` on `[text | video | action]`).
//!
//! The candle path (block.rs) splits heads with a transposed copy, runs the QK LayerNorm, slices
//! and concatenates around RoPE, materialises `[B, H, chunk, S]` f32 scores, runs a separate
//! softmax and a second matmul, then transposes back: six full copies of Q/K plus the scores,
//! each kept alive for the backward when training. Here, on CPU, two differentiable ops:
//!
//! - [`qk_norm_rope`] ([`super::fused_norm`]): one pass per `(token, head)` row, reading the
//!   projection output in its `[B, S, H·hd]` layout: LayerNorm and, on video rows, the
//!   interleaved RoPE rotation, written as `[B, S, H, hd]` f32 — no transposes, no cat.
//! - [`attention`] ([`super::flash`]): flash-style tiling; the backward recomputes the
//!   probabilities from Q, K and the saved log-sum-exp, so no `[B, H, S, S]` tensor exists.
//!
//! Inference and training run the same ops; other devices keep the candle path, and
//! [`set_fused`] (or `VIDEOVLA_FUSED_KERNELS=0`) turns the fused kernels off process-wide, e.g.
//! to compare.

pub use super::flash::attention;
pub use super::fused::{fused_enabled, set_fused, FUSED_ENV};
use super::fused_norm::{norm_rope, rotation};
use super::rope::RopeTables;
use candle_core::{DType, Tensor};

/// QK LayerNorm (+ RoPE on the video rows) of a projection output, differentiable.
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
    if weight.elem_count() != hd || bias.elem_count() != hd {
        candle_core::bail!(
            "qk_norm_rope: norm params of {} for head dim {hd}",
            weight.elem_count()
        );
    }
    let rot = match rope {
        Some((r, start, len)) => {
            if r.len() < len || r.cos.dim(1)? != hd {
                candle_core::bail!(
                    "qk_norm_rope: rope tables {:?} for {len} video rows of head dim {hd}",
                    r.cos.dims()
                );
            }
            Some(rotation(&r.cos, &r.sin, (start, len), (s, heads))?)
        }
        None => None,
    };
    let t = norm_rope(x, weight, bias, hd, eps, rot)?.reshape((b, s, heads, hd))?;
    match round_to {
        Some(dt) if dt != DType::F32 => t.to_dtype(dt)?.to_dtype(DType::F32),
        _ => Ok(t),
    }
}

/// Whether the fused path applies to these tensors: fused kernels on, CPU, f32/bf16.
pub fn usable(ts: &[&Tensor]) -> bool {
    fused_enabled()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::BF16))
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
    use candle_core::Device;

    /// The candle reference: the op sequence of block.rs `Attention::forward` (with the RoPE
    /// rotation of `RopeTables::apply` written out), computed in `dt` (f32, or f64 for the
    /// gradient checks; the result is cast back to f32).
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
        dt: DType,
    ) -> Tensor {
        let (b, s, d) = q.dims3().unwrap();
        let hd = d / heads;
        let c = |t: &Tensor| t.to_dtype(dt).unwrap();
        let split = |t: &Tensor| {
            c(t).reshape((b, s, heads, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let ln = |t: &Tensor, (w, bb): (&Tensor, &Tensor)| {
            candle_nn::ops::layer_norm_slow(t, &c(w), &c(bb), 1e-6).unwrap()
        };
        let mut qh = ln(&split(q), nq);
        let mut kh = ln(&split(k), nk);
        if let Some((r, start, len)) = rope {
            let apply = |x: &Tensor| {
                let (b, h, n, d) = x.dims4().unwrap();
                let pairs = x.reshape((b, h, n, d / 2, 2)).unwrap();
                let a = pairs.narrow(4, 0, 1).unwrap();
                let bb = pairs.narrow(4, 1, 1).unwrap();
                let rot = Tensor::cat(&[&bb.neg().unwrap(), &a], 4)
                    .unwrap()
                    .reshape((b, h, n, d))
                    .unwrap();
                let cos = c(&r.cos.narrow(0, 0, n).unwrap());
                let sin = c(&r.sin.narrow(0, 0, n).unwrap());
                (x.broadcast_mul(&cos).unwrap() + rot.broadcast_mul(&sin).unwrap()).unwrap()
            };
            let rot = |t: &Tensor| {
                let parts = [
                    t.narrow(2, 0, start).unwrap(),
                    apply(&t.narrow(2, start, len).unwrap().contiguous().unwrap()),
                    t.narrow(2, start + len, s - start - len).unwrap(),
                ];
                Tensor::cat(&parts, 2).unwrap()
            };
            qh = rot(&qh);
            kh = rot(&kh);
        }
        let vh = split(v);
        let scale = 1.0 / (hd as f64).sqrt();
        let mut scores = (qh.matmul(&kh.t().unwrap()).unwrap() * scale).unwrap();
        if let Some(lim) = limit {
            let mut m = vec![0f32; s * s];
            for row in m.chunks_mut(s).take(lim) {
                row[lim..].iter_mut().for_each(|c| *c = f32::NEG_INFINITY);
            }
            let m = Tensor::from_vec(m, (s, s), &Device::Cpu).unwrap();
            scores = scores.broadcast_add(&c(&m)).unwrap();
        }
        let p = candle_nn::ops::softmax(&scores, candle_core::D::Minus1).unwrap();
        p.matmul(&vh)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, s, d))
            .unwrap()
            .to_dtype(DType::F32)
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
            DType::F32,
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
    fn bf16_inputs_stay_close() {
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
    }

    /// Gradients of `Σ out ∘ R` with respect to q, k, v and both norms' weight and bias: the
    /// fused ops' backward against the candle-op graph's.
    fn grad_case(
        b: usize,
        text: usize,
        grid: (usize, usize, usize),
        act: usize,
        heads: usize,
        hd: usize,
        causal: bool,
    ) {
        use candle_core::Var;
        let dev = Device::Cpu;
        let video = grid.0 * grid.1 * grid.2;
        let s = text + video + act;
        let d = heads * hd;
        let var = |t: Tensor| Var::from_tensor(&t).unwrap();
        let seed = (b * 1000 + s * 10 + heads) as u64;
        let r = |i: u64, std: f32| crate::test_util::seeded_randn(seed + i, 0.0, std, (b, s, d));
        let (q, k, v) = (var(r(1, 2.0)), var(r(2, 2.0)), var(r(3, 1.0)));
        let p = |i: u64, mean: f32| var(crate::test_util::seeded_randn(seed + i, mean, 0.3, hd));
        let (wq, bq, wk, bk) = (p(4, 1.0), p(5, 0.0), p(6, 1.0), p(7, 0.0));
        let upstream = r(8, 1.0);
        let tables = RopeTables::new(hd, grid, RopeGrid::Integer, (grid.1, grid.2), &dev).unwrap();
        let rope = Some((&tables, text, video));
        let limit = causal.then_some(text + video);
        let loss = |out: Tensor| (out * &upstream).unwrap().sum_all().unwrap();
        let graph = |dt| {
            loss(reference(
                q.as_tensor(),
                k.as_tensor(),
                v.as_tensor(),
                heads,
                (wq.as_tensor(), bq.as_tensor()),
                (wk.as_tensor(), bk.as_tensor()),
                rope,
                limit,
                dt,
            ))
            .backward()
            .unwrap()
        };
        let (want, candle32) = (graph(DType::F64), graph(DType::F32));
        let got = loss(
            fused_attention(
                q.as_tensor(),
                k.as_tensor(),
                v.as_tensor(),
                heads,
                (wq.as_tensor(), bq.as_tensor(), 1e-6),
                (wk.as_tensor(), bk.as_tensor(), 1e-6),
                rope,
                limit,
            )
            .unwrap()
            .unwrap(),
        )
        .backward()
        .unwrap();
        for (name, t) in [
            ("q", &q),
            ("k", &k),
            ("v", &v),
            ("norm_q.weight", &wq),
            ("norm_q.bias", &bq),
            ("norm_k.weight", &wk),
            ("norm_k.bias", &bk),
        ] {
            let grad = |g: &candle_core::backprop::GradStore| {
                g.get(t.as_tensor())
                    .unwrap_or_else(|| panic!("no gradient for {name}"))
                    .clone()
            };
            let w = grad(&want);
            // rel-L2, or the plain max error where the exact gradient is zero (a key-norm bias
            // that RoPE leaves unrotated: softmax ignores a shift shared by every key).
            let err = |g: &Tensor| {
                let n = w
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                if n == 0.0 {
                    crate::test_util::max_abs_diff(g, &w)
                } else {
                    rel_l2(g, &w)
                }
            };
            let (e, e32) = (err(&grad(&got)), err(&grad(&candle32)));
            // The norm-bias gradients are sums over rows that nearly cancel (softmax ignores a
            // shift shared by every key; only RoPE breaks it), where the candle graph's own f32
            // error can pass 1e-6: there the bound is 1.5x the candle graph's error.
            assert!(
                e <= 1e-6f32.max(1.5 * e32),
                "b {b} s {s} heads {heads} hd {hd} causal {causal}: d{name} rel-L2 {e} \
                 against f64 (candle f32 graph: {e32})"
            );
        }
    }

    #[test]
    fn fused_gradients_match_candle_ops() {
        // Odd sizes: tiles of 64 with remainders, text/video/action splits off tile boundaries.
        grad_case(2, 7, (2, 3, 5), 6, 3, 16, false);
        grad_case(2, 7, (2, 3, 5), 6, 3, 16, true);
        grad_case(1, 70, (1, 4, 9), 5, 2, 64, true);
        grad_case(1, 1, (1, 1, 1), 0, 1, 8, false);
        grad_case(3, 13, (3, 5, 7), 6, 2, 32, true);
    }
}
