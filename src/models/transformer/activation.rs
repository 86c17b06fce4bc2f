//! Vectorised CPU elementwise kernels for the DiT: the tanh-GELU of the feed-forward
//! (diffusers `FeedForward(activation_fn="gelu-approximate")`) and the `exp` the fused attention
//! softmax uses.
//!
//! candle's CPU `gelu` calls glibc `tanhf` per element (one scalar call each, ~15% of a DiT
//! forward in `perf`). Here `0.5·x·(1 + tanh z) = x·sigmoid(2z) = x / (1 + e^{-2z})` with
//! `z = √(2/π)(x + 0.044715 x³)`, and `e^y` is a branch-free range reduction (`y = n ln 2 + r`)
//! with a degree-7 Taylor polynomial on |r| ≤ ln2/2 (relative error < 1e-8), written so LLVM
//! vectorises it; AVX-512 / AVX2 copies are picked at run time. The sigmoid form has no
//! `1 + tanh` cancellation, so it is at least as accurate as the reference for x < 0.
//!
//! The op is differentiable: its backward is `d/dx [x·σ(2z)] = σ + 2x·σ(1 − σ)·z'` with the same
//! `exp`, so training and inference run the same kernel on CPU; other devices keep candle's
//! `gelu`.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

/// `√(2/π)`, the tanh-GELU argument scale.
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
/// Cubic coefficient of the tanh-GELU argument.
const GELU_CUBIC: f32 = 0.044_715;
/// Inputs of `exp` are clamped to this range (f32 overflows above ~88.72, and below -87.33 the
/// result is subnormal, which the bit-built 2^n cannot form).
const EXP_MAX: f32 = 88.0;
const EXP_MIN: f32 = -87.0;
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in a high part exact in f32 (few mantissa bits) and the remainder (Cody-Waite).
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5·2^23: adding it rounds an f32 in (-2^22, 2^22) to an integer held in the low mantissa bits.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// Elements per parallel work item (enough to amortise rayon's scheduling).
const PAR_CHUNK: usize = 1 << 14;

/// `e^x` for f32, branch-free (vectorisable); relative error < 1e-8 before the final rounding
/// for x in [-87, 88]; clamped outside (e^{-87} ≈ 1.6e-38, exp(88) ≈ 1.65e38).
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(EXP_MIN, EXP_MAX);
    let t = x * LOG2_E + ROUND_MAGIC;
    let n = t - ROUND_MAGIC;
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Taylor e^r = Σ r^k / k!, k ≤ 7 (|r| ≤ 0.347: truncation ≤ r^8/8! ≈ 5e-9).
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let scale = f32::from_bits(((ni + 127) as u32) << 23);
    p * scale
}

/// tanh-GELU of one value as `x·sigmoid(2z)`.
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let z = SQRT_2_OVER_PI * x * (1.0 + GELU_CUBIC * x * x);
    let a = -2.0 * z;
    let y = x / (1.0 + exp_f32(a));
    // Past the exp clamp the true value is below f32's normal range: 0 (a select, vectorised).
    if a > EXP_MAX {
        0.0 * x
    } else {
        y
    }
}

#[inline(always)]
fn gelu_slice_generic(src: &[f32], dst: &mut [f32]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = gelu_one(x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_slice_avx512(src: &[f32], dst: &mut [f32]) {
    gelu_slice_generic(src, dst)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_slice_avx2(src: &[f32], dst: &mut [f32]) {
    gelu_slice_generic(src, dst)
}

/// The derivative of the tanh-GELU at `x`, times the incoming gradient `g`.
#[inline(always)]
fn gelu_grad_one(x: f32, g: f32) -> f32 {
    let x2 = x * x;
    let z = SQRT_2_OVER_PI * x * (1.0 + GELU_CUBIC * x2);
    let dz = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_CUBIC * x2);
    let a = -2.0 * z;
    let e = exp_f32(a);
    let sig = 1.0 / (1.0 + e);
    // 1 − σ = e·σ without the cancellation; past the exp clamp σ underflows to 0.
    let sig = if a > EXP_MAX { 0.0 } else { sig };
    g * (sig + 2.0 * x * sig * (e * sig) * dz)
}

#[inline(always)]
fn gelu_grad_slice_generic(x: &[f32], g: &mut [f32]) {
    for (g, &x) in g.iter_mut().zip(x) {
        *g = gelu_grad_one(x, *g);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_grad_slice_avx512(x: &[f32], g: &mut [f32]) {
    gelu_grad_slice_generic(x, g)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_grad_slice_avx2(x: &[f32], g: &mut [f32]) {
    gelu_grad_slice_generic(x, g)
}

/// `g ← g · gelu'(x)` (same length), with the widest vector unit available.
fn gelu_grad_slice(x: &[f32], g: &mut [f32]) {
    debug_assert_eq!(x.len(), g.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked above).
            return unsafe { gelu_grad_slice_avx512(x, g) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            return unsafe { gelu_grad_slice_avx2(x, g) };
        }
    }
    gelu_grad_slice_generic(x, g)
}

/// tanh-GELU of `src` into `dst` (same length), with the widest vector unit available.
pub(crate) fn gelu_slice(src: &[f32], dst: &mut [f32]) {
    debug_assert_eq!(src.len(), dst.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked above).
            return unsafe { gelu_slice_avx512(src, dst) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            return unsafe { gelu_slice_avx2(src, dst) };
        }
    }
    gelu_slice_generic(src, dst)
}

#[inline(always)]
fn exp_sub_slice_generic(x: &mut [f32], max: f32) -> f32 {
    let mut sum = 0f32;
    // Eight partial sums so the reduction vectorises (the order differs from a serial sum by
    // a few ulps, well inside f32 softmax tolerance).
    let mut acc = [0f32; 8];
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c.iter_mut()) {
            *v = exp_f32(*v - max);
            *a += *v;
        }
    }
    for v in chunks.into_remainder() {
        *v = exp_f32(*v - max);
        sum += *v;
    }
    sum + acc.iter().sum::<f32>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn exp_sub_slice_avx512(x: &mut [f32], max: f32) -> f32 {
    exp_sub_slice_generic(x, max)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_sub_slice_avx2(x: &mut [f32], max: f32) -> f32 {
    exp_sub_slice_generic(x, max)
}

/// `x ← e^{x − max}` in place; returns the sum of the new values (the softmax denominator).
pub(crate) fn exp_sub_slice(x: &mut [f32], max: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked above).
            return unsafe { exp_sub_slice_avx512(x, max) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            return unsafe { exp_sub_slice_avx2(x, max) };
        }
    }
    exp_sub_slice_generic(x, max)
}

/// The fused tanh-GELU as a candle op (CPU f32 / bf16 / f16; computed in f32).
struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "videovla-gelu-tanh"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("gelu: contiguous input expected".into()))?;
        let shape = layout.shape().clone();
        let out = match storage {
            CpuStorage::F32(v) => {
                let src = &v[start..end];
                let mut dst = vec![0f32; src.len()];
                dst.par_chunks_mut(PAR_CHUNK)
                    .zip(src.par_chunks(PAR_CHUNK))
                    .for_each(|(d, s)| gelu_slice(s, d));
                CpuStorage::F32(dst)
            }
            CpuStorage::BF16(v) => CpuStorage::BF16(map_half(
                &v[start..end],
                |x| x.to_f32(),
                half::bf16::from_f32,
            )),
            CpuStorage::F16(v) => CpuStorage::F16(map_half(
                &v[start..end],
                |x| x.to_f32(),
                half::f16::from_f32,
            )),
            _ => candle_core::bail!("gelu: f32, bf16 or f16 expected"),
        };
        Ok((out, shape))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let xs = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mut g = grad.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        g.par_chunks_mut(PAR_CHUNK)
            .zip(xs.par_chunks(PAR_CHUNK))
            .for_each(|(g, x)| gelu_grad_slice(x, g));
        Ok(Some(
            Tensor::from_vec(g, x.shape(), x.device())?.to_dtype(x.dtype())?,
        ))
    }
}

/// Half-precision inputs: widen a chunk to f32, apply the f32 kernel, narrow back (as candle's
/// own bf16 `gelu` computes in f32).
fn map_half<T: Copy + Send + Sync + Default>(
    src: &[T],
    widen: impl Fn(T) -> f32 + Sync,
    narrow: impl Fn(f32) -> T + Sync,
) -> Vec<T> {
    let mut dst = vec![T::default(); src.len()];
    dst.par_chunks_mut(PAR_CHUNK)
        .zip(src.par_chunks(PAR_CHUNK))
        .for_each(|(d, s)| {
            let wide: Vec<f32> = s.iter().map(|&x| widen(x)).collect();
            let mut out = vec![0f32; wide.len()];
            gelu_slice(&wide, &mut out);
            for (d, &y) in d.iter_mut().zip(&out) {
                *d = narrow(y);
            }
        });
    dst
}

/// tanh-GELU (`gelu-approximate`): the fused, differentiable kernel on CPU tensors (when
/// [`super::fused::fused_enabled`]), candle's `gelu` otherwise.
pub fn gelu_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    let fast = super::fused::fused_enabled()
        && x.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::BF16 | DType::F16);
    if fast {
        x.contiguous()?.apply_op1(GeluTanh)
    } else {
        x.gelu()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The reference in f64, as `x·sigmoid(2z)` (equal to `0.5x(1 + tanh z)`, without its
    /// cancellation for x ≪ 0).
    fn gelu_f64(x: f64) -> f64 {
        let z = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
        x / (1.0 + (-2.0 * z).exp())
    }

    fn inputs() -> Vec<f32> {
        // Dense on [-12, 12] plus extremes and an odd length (tail handling).
        let mut v: Vec<f32> = (0..24_001).map(|i| -12.0 + i as f32 * 0.001).collect();
        v.extend([
            0.0, -0.0, 1e-30, -1e-30, 1e-3, -1e-3, 30.0, -30.0, 1e4, -1e4, 88.0,
        ]);
        assert_eq!(v.len() % 3, 0);
        v
    }

    #[test]
    fn exp_matches_f64_to_1e7_relative() {
        for i in 0..20_000 {
            let x = -87.0 + i as f32 * (175.0 / 20_000.0);
            let got = exp_f32(x) as f64;
            let want = (x as f64).exp();
            assert!(
                ((got - want) / want).abs() < 2e-7,
                "exp({x}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn gelu_matches_f64_reference_elementwise() {
        let v = inputs();
        let mut out = vec![0f32; v.len()];
        gelu_slice(&v, &mut out);
        for (&x, &y) in v.iter().zip(&out) {
            let want = gelu_f64(x as f64);
            let err = (y as f64 - want).abs();
            // Relative 1e-6 of the value, plus the conditioning of the tail: for x ≪ 0 the
            // value is ≈ x·e^{2z}, so the f32 rounding of z (a few ulps of |z|) becomes a
            // relative error of ≈ 2·|Δz| (any f32 evaluation has it; 8e-6 at x = −9.2).
            // For x < −10 the value is below f32's normal range (< 1e-37) and the clamped exp
            // gives ~1e-37 instead of ~0: compared absolutely.
            let z = (SQRT_2_OVER_PI * x * (1.0 + GELU_CUBIC * x * x)).abs() as f64;
            let rel = 1e-6 + 2.0 * 4.0 * z * f32::EPSILON as f64;
            assert!(
                err <= rel * want.abs() + 1e-35,
                "gelu({x}) = {y}, want {want} (err {err})"
            );
        }
    }

    #[test]
    fn fused_gelu_matches_candle_gelu_f32_and_bf16() {
        let v = inputs();
        let n = v.len();
        let x = Tensor::from_vec(v, (3, n / 3), &Device::Cpu).unwrap();
        let want = x.gelu().unwrap();
        let got = gelu_tanh(&x).unwrap();
        // candle's `0.5x(1 + tanh z)` loses bits to cancellation for x < 0, so compare with an
        // absolute bound scaled by |x| plus the relative bound.
        let (xs, ws, gs) = (
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            want.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            got.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        for ((&x, &w), &g) in xs.iter().zip(&ws).zip(&gs) {
            assert!(
                (w - g).abs() <= 1e-6 * w.abs() + 1.2e-7 * x.abs().min(1.0),
                "x {x}: candle {w}, fused {g}"
            );
        }
        // Non-contiguous input and bf16 go through the same op.
        let xt = x.t().unwrap();
        let d = crate::test_util::max_abs_diff(&gelu_tanh(&xt).unwrap(), &xt.gelu().unwrap());
        assert!(d < 1e-5, "{d}");
        let xb = x.to_dtype(DType::BF16).unwrap();
        let d = crate::test_util::max_abs_diff(&gelu_tanh(&xb).unwrap(), &xb.gelu().unwrap());
        // One bf16 ulp at |y| ≤ 1e4.
        assert!(d <= 64.0, "{d}");
    }

    /// The derivative of [`gelu_f64`].
    fn gelu_grad_f64(x: f64) -> f64 {
        let c = (2.0 / std::f64::consts::PI).sqrt();
        let z = c * (x + 0.044715 * x * x * x);
        let t = z.tanh();
        0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x)
    }

    #[test]
    fn fused_gelu_backward_matches_f64_and_candle() {
        let xs = inputs();
        let n = xs.len();
        let v = Var::from_tensor(&Tensor::from_vec(xs.clone(), n, &Device::Cpu).unwrap()).unwrap();
        let up: Vec<f32> = (0..n).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let up = Tensor::from_vec(up, n, &Device::Cpu).unwrap();
        let grad = |y: Tensor| {
            let g = (y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            g.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap()
        };
        let got = grad(gelu_tanh(v.as_tensor()).unwrap());
        let candle = grad(v.as_tensor().gelu().unwrap());
        let ups = up.to_vec1::<f32>().unwrap();
        for (i, &x) in xs.iter().enumerate() {
            let want = gelu_grad_f64(f64::from(x)) * f64::from(ups[i]);
            assert!(
                (f64::from(got[i]) - want).abs() <= 1e-6 * want.abs() + 1e-6,
                "x {x}: fused {}, f64 {want}",
                got[i]
            );
            assert!(
                (got[i] - candle[i]).abs() <= 1e-5 * candle[i].abs() + 1e-5,
                "x {x}: fused {}, candle {}",
                got[i],
                candle[i]
            );
        }
    }
}
