//! Direct kernels for the VAE's small "same" frame convolutions (stride 1, kernel `2·pad + 1`,
//! depth `K = k_t·C·k_h·k_w` in 3..=512): the forward and the input gradient without an im2col
//! matrix, reading a zero-padded copy of the frames instead. At the demo VAE's widths (8-16
//! channels) the im2col matrix is ~27× the input and the GEMM's packing copies it again, so these
//! layers ran at a small fraction of the FMA peak.
//!
//! Both kernels keep the GEMM path's floating-point order, so their results are bit-identical to
//! it (tested): for `K <= 512` the GEMM runs one depth block whose microkernel accumulates each
//! output from +0 by one FMA per depth index in order, then adds the pre-filled destination; the
//! forward here does the same per output. The input gradient `col2im(Wᵀ·∂Y)` sums over `C_out`
//! by FMA from +0, then adds the taps into `∂X` in the column order `(k_h, k_w)` per output frame
//! in order; the gather below adds the same values in the same order. Taps that fall on padding
//! add a ±0 (GEMM: products with im2col's zeros; here: the padded copy's zeros), which never
//! changes a sum that starts from +0.

/// The largest GEMM depth the GEMM runs as one block (`gemm-common`: `kc >= min(k, 512)`).
pub(crate) const MAX_DEPTH: usize = 512;

/// One frame convolution's shape, for the direct kernels.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub c: usize,
    pub co: usize,
    pub kt: usize,
    /// Spatial kernel size (square).
    pub k: usize,
    pub pad: usize,
    pub h: usize,
    pub w: usize,
}

impl Geometry {
    /// Whether the direct kernels run and compute exactly what the im2col + GEMM path does: an
    /// x86-64 machine with AVX2 + FMA (elsewhere gemm's own kernels may round differently), stride 1,
    /// "same" padding, one GEMM depth block, and none of the GEMM's special small paths
    /// (`gevv` for depth <= 2, `gemv` for one output channel, one-pixel outputs).
    pub fn direct(&self, stride: usize, kh: usize, kw: usize) -> bool {
        let depth = self.kt * self.c * self.k * self.k;
        kernels_available()
            && stride == 1
            && kh == kw
            && kh == self.k
            && self.k == 2 * self.pad + 1
            && (3..=MAX_DEPTH).contains(&depth)
            && self.co >= 3
            && self.h >= 2
            && self.w >= 2
    }

    pub fn depth(&self) -> usize {
        self.kt * self.c * self.k * self.k
    }

    /// Padded plane width / height.
    pub fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }

    pub fn hp(&self) -> usize {
        self.h + 2 * self.pad
    }

    /// Floats of one zero-padded input frame `[C, H + 2p, W + 2p]`.
    pub fn padded_frame(&self) -> usize {
        self.c * self.hp() * self.wp()
    }

    /// Offsets of the depth index `r = (t, c, y, x)` into the padded frames, im2col's row order.
    pub fn tap_offsets(&self) -> Vec<usize> {
        let (wp, plane) = (self.wp(), self.hp() * self.wp());
        let mut offs = Vec::with_capacity(self.depth());
        for t in 0..self.kt {
            for ci in 0..self.c {
                for ky in 0..self.k {
                    for kx in 0..self.k {
                        offs.push(t * self.padded_frame() + ci * plane + ky * wp + kx);
                    }
                }
            }
        }
        offs
    }
}

/// Copies `planes` (`n` planes of `h × w`) into `dst` (`n` planes of `(h + 2p) × (w + 2p)`),
/// zero borders.
pub(crate) fn pad_planes(src: &[f32], h: usize, w: usize, pad: usize, dst: &mut [f32]) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    for (s, d) in src.chunks_exact(h * w).zip(dst.chunks_exact_mut(hp * wp)) {
        d[..pad * wp].fill(0.0);
        d[(pad + h) * wp..].fill(0.0);
        for (sr, dr) in s
            .chunks_exact(w)
            .zip(d[pad * wp..(pad + h) * wp].chunks_exact_mut(wp))
        {
            dr[..pad].fill(0.0);
            dr[pad..pad + w].copy_from_slice(sr);
            dr[pad + w..].fill(0.0);
        }
    }
}

/// Output rows `y0..y1` of one output frame: `dst[co][y][x] += Σ_r w[co·K + r] · src[offs[r] +
/// y·W_p + x]`, the sum formed from +0 in `r` order. `src` starts at the output frame's first
/// padded input frame; `dst` at the output frame, planes `plane_out` apart (pre-filled with the
/// bias, or residual + bias).
///
/// # Safety
/// `src` must hold the taps `offs` of every output pixel of the rows, `dst` the `co` planes.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn forward_rows(
    g: &Geometry,
    wk: &[f32],
    offs: &[usize],
    src: *const f32,
    y0: usize,
    y1: usize,
    dst: *mut f32,
    plane_out: usize,
) {
    #[cfg(target_arch = "x86_64")]
    simd::forward_rows(g, wk, offs, src, y0, y1, dst, plane_out);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, wk, offs, src, y0, y1, dst, plane_out);
        unreachable!("the direct kernels run on x86-64 only (Geometry::direct)");
    }
}

/// The input gradient of one output frame, added onto its `k_t` input frames: for every input
/// frame `t`, channel and pixel, in `(k_h, k_w)` order, `dx += Σ_co w[co·K + r] · gp[co][y + 2p -
/// k_y][x + 2p - k_x]` (the inner sum from +0 in `co` order). `gp` is the output frame's gradient
/// `[C_out, H + 2p, W + 2p]` with zero borders; `dx` the `k_t` input frames `[C, H, W]`.
pub(crate) fn input_grad_frame(g: &Geometry, wk: &[f32], gp: &[f32], dx: &mut [f32]) {
    let frame_in = g.c * g.h * g.w;
    assert!(gp.len() >= g.co * g.hp() * g.wp() && dx.len() >= g.kt * frame_in);
    assert!(wk.len() >= g.co * g.depth());
    #[cfg(target_arch = "x86_64")]
    // SAFETY: every index below stays inside the planes asserted above; AVX2 + FMA were
    // detected by `Geometry::direct`.
    unsafe {
        simd::input_grad_frame(g, wk, gp.as_ptr(), dx.as_mut_ptr())
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("the direct kernels run on x86-64 only (Geometry::direct)");
}

/// Whether this machine runs the direct kernels (x86-64 with AVX2 + FMA).
pub(crate) fn kernels_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return simd::available();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Scalar input gradient of every channel for pixels `x0..W` of every row (the SIMD kernel's
/// tail; inlined into its AVX2 + FMA context, so `mul_add` is one FMA).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn input_grad_scalar(g: &Geometry, wk: &[f32], gp: *const f32, dx: *mut f32, x0: usize) {
    let (k, kk, p2) = (g.depth(), g.k * g.k, 2 * g.pad);
    let (wp, gplane) = (g.wp(), g.hp() * g.wp());
    for t in 0..g.kt {
        for ci in 0..g.c {
            let r0 = (t * g.c + ci) * kk;
            for y in 0..g.h {
                for x in x0..g.w {
                    let d = dx.add(((t * g.c + ci) * g.h + y) * g.w + x);
                    let mut v = *d;
                    for ky in 0..g.k {
                        for kx in 0..g.k {
                            let r = r0 + ky * g.k + kx;
                            let at = (y + p2 - ky) * wp + x + p2 - kx;
                            let mut c = 0f32;
                            for co in 0..g.co {
                                c = (*gp.add(co * gplane + at)).mul_add(wk[co * k + r], c);
                            }
                            v += c;
                        }
                    }
                    *d = v;
                }
            }
        }
    }
}

/// The depth block (in pixels) of the GEMM behind `∂W = ∂Y · colᵀ` where the direct kernel
/// reproduces it, else `None`. The GEMM runs transposed (`[K, C_out]` over `P` pixels) and blocks
/// the depth by `gemm-common`'s `kernel_params`, which depend on the kernel's tile (16 × 6 for
/// the AVX2 f32 kernel) and the caches, so this is offered where that kernel runs (AVX2 + FMA,
/// no AVX-512), with output channels in whole vectors and outside the GEMM's small-size paths.
pub(crate) fn weight_grad_block(
    g: &Geometry,
    stride: usize,
    kh: usize,
    kw: usize,
) -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    {
        let (m, n, depth) = (g.depth(), g.co, g.h * g.w);
        let ok = g.direct(stride, kh, kw)
            && simd::gemm_runs_avx2()
            && n.is_multiple_of(8)
            && m * n > 16 * 16
            && depth >= 3;
        if !ok {
            return None;
        }
        Some(if m <= 64 && n <= 64 {
            depth.min(512)
        } else {
            gemm_common::cache::kernel_params(m, n, depth, 16, 6, std::mem::size_of::<f32>()).kc
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, stride, kh, kw);
        None
    }
}

/// Pixel offsets of the output pixels (row-major) into a padded plane.
pub(crate) fn pixel_offsets(g: &Geometry) -> Vec<usize> {
    (0..g.h)
        .flat_map(|y| (0..g.w).map(move |x| y * g.wp() + x))
        .collect()
}

/// The ∂W partial of one output frame added onto `dw` `[C_out, K]`, in the GEMM's order: per
/// `(co, r)`, depth blocks of `block` pixels in order, each summed from +0 by FMA in pixel
/// order, then added. `xp`: the output frame's `k_t` zero-padded input frames; `gt`: its ∂Y
/// transposed to `[P, C_out]`; `offs` from [`Geometry::tap_offsets`], `pix` from
/// [`pixel_offsets`]. Only where [`weight_grad_block`] returned `block`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn weight_grad_frame(
    g: &Geometry,
    offs: &[usize],
    pix: &[usize],
    block: usize,
    xp: &[f32],
    gt: &[f32],
    dw: &mut [f32],
) {
    let k = g.depth();
    assert!(offs.len() == k && pix.len() == g.h * g.w && block > 0);
    assert!(xp.len() >= g.kt * g.padded_frame() && gt.len() >= pix.len() * g.co);
    assert!(dw.len() >= g.co * k && g.co.is_multiple_of(8));
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the taps and pixels index the padded frames asserted above; AVX2 + FMA were
    // detected by `weight_grad_block`.
    unsafe {
        simd::weight_grad_frame(g, offs, pix, block, xp.as_ptr(), gt.as_ptr(), dw)
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::Geometry;
    use std::arch::x86_64::*;

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }

    /// Whether `gemm` dispatches f32 to its AVX2 kernel (it prefers AVX-512 where present).
    pub(super) fn gemm_runs_avx2() -> bool {
        available() && !std::arch::is_x86_feature_detected!("avx512f")
    }

    /// `RT` taps × 8 output channels of ∂W, over all depth blocks.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dw_tile<const RT: usize>(
        offs: &[usize],
        pix: &[usize],
        block: usize,
        xp: *const f32,
        gt: *const f32,
        co: usize,
        cg: usize,
        k: usize,
        r0: usize,
        dw: &mut [f32],
    ) {
        let mut base = [xp; RT];
        for (j, b) in base.iter_mut().enumerate() {
            *b = xp.add(offs[r0 + j]);
        }
        let g0 = gt.add(cg * 8);
        for chunk in pix.chunks(block) {
            let start = chunk.as_ptr().offset_from(pix.as_ptr()) as usize;
            let mut acc = [_mm256_setzero_ps(); RT];
            for (i, &px) in chunk.iter().enumerate() {
                let gv = _mm256_loadu_ps(g0.add((start + i) * co));
                for (a, b) in acc.iter_mut().zip(&base) {
                    *a = _mm256_fmadd_ps(_mm256_set1_ps(*b.add(px)), gv, *a);
                }
            }
            for (j, &a) in acc.iter().enumerate() {
                let mut lanes = [0f32; 8];
                _mm256_storeu_ps(lanes.as_mut_ptr(), a);
                for (l, &v) in lanes.iter().enumerate() {
                    dw[(cg * 8 + l) * k + r0 + j] += v;
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn weight_grad_frame(
        g: &Geometry,
        offs: &[usize],
        pix: &[usize],
        block: usize,
        xp: *const f32,
        gt: *const f32,
        dw: &mut [f32],
    ) {
        let k = g.depth();
        for cg in 0..g.co / 8 {
            let mut r0 = 0;
            while r0 < k {
                let rt = (k - r0).min(8);
                macro_rules! tile {
                    ($($n:literal)*) => {
                        match rt {
                            $($n => dw_tile::<$n>(offs, pix, block, xp, gt, g.co, cg, k, r0, dw),)*
                            _ => unreachable!("tap tile of 1..=8"),
                        }
                    };
                }
                tile!(1 2 3 4 5 6 7 8);
                r0 += rt;
            }
        }
    }

    /// `CT` output channels × `XV` vectors of 8 pixels: one register tile of the forward.
    #[inline(always)]
    unsafe fn fwd_tile<const CT: usize, const XV: usize>(
        src: *const f32,
        offs: &[usize],
        w: *const f32,
        k: usize,
        dst: *mut f32,
        plane_out: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); XV]; CT];
        for (r, &o) in offs.iter().enumerate() {
            let p = src.add(o);
            let mut v = [_mm256_setzero_ps(); XV];
            for (j, vj) in v.iter_mut().enumerate() {
                *vj = _mm256_loadu_ps(p.add(8 * j));
            }
            for (c, acc_c) in acc.iter_mut().enumerate() {
                let wb = _mm256_set1_ps(*w.add(c * k + r));
                for (a, &vj) in acc_c.iter_mut().zip(&v) {
                    *a = _mm256_fmadd_ps(vj, wb, *a);
                }
            }
        }
        for (c, acc_c) in acc.iter().enumerate() {
            for (j, &a) in acc_c.iter().enumerate() {
                let d = dst.add(c * plane_out + 8 * j);
                _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), a));
            }
        }
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn fwd_channels<const CT: usize>(
        g: &Geometry,
        wk: &[f32],
        offs: &[usize],
        src: *const f32,
        y: usize,
        co0: usize,
        dst: *mut f32,
        plane_out: usize,
    ) {
        let k = g.depth();
        let w = wk.as_ptr().add(co0 * k);
        let s = src.add(y * g.wp());
        let d = dst.add(co0 * plane_out + y * g.w);
        let mut x = 0;
        while x + 16 <= g.w {
            fwd_tile::<CT, 2>(s.add(x), offs, w, k, d.add(x), plane_out);
            x += 16;
        }
        if x + 8 <= g.w {
            fwd_tile::<CT, 1>(s.add(x), offs, w, k, d.add(x), plane_out);
            x += 8;
        }
        for xi in x..g.w {
            for c in 0..CT {
                let mut acc = 0f32;
                for (r, &o) in offs.iter().enumerate() {
                    acc = (*s.add(xi + o)).mul_add(*w.add(c * k + r), acc);
                }
                *d.add(c * plane_out + xi) += acc;
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn forward_rows(
        g: &Geometry,
        wk: &[f32],
        offs: &[usize],
        src: *const f32,
        y0: usize,
        y1: usize,
        dst: *mut f32,
        plane_out: usize,
    ) {
        for y in y0..y1 {
            let mut co0 = 0;
            while co0 < g.co {
                match g.co - co0 {
                    1 => fwd_channels::<1>(g, wk, offs, src, y, co0, dst, plane_out),
                    2 => fwd_channels::<2>(g, wk, offs, src, y, co0, dst, plane_out),
                    3 => fwd_channels::<3>(g, wk, offs, src, y, co0, dst, plane_out),
                    _ => fwd_channels::<4>(g, wk, offs, src, y, co0, dst, plane_out),
                }
                co0 += 4;
            }
        }
    }

    /// `CT` input channels × 8 pixels of one input row: one register tile of the input gradient.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn grad_tile<const CT: usize>(
        g: &Geometry,
        wk: &[f32],
        gp: *const f32,
        dx: *mut f32,
        t: usize,
        ci0: usize,
        y: usize,
        x: usize,
    ) {
        let (k, kk, p2) = (g.depth(), g.k * g.k, 2 * g.pad);
        let (wp, gplane, plane) = (g.wp(), g.hp() * g.wp(), g.h * g.w);
        let d0 = dx.add(((t * g.c + ci0) * g.h + y) * g.w + x);
        let mut d = [_mm256_setzero_ps(); CT];
        for (j, dj) in d.iter_mut().enumerate() {
            *dj = _mm256_loadu_ps(d0.add(j * plane));
        }
        let r0 = (t * g.c + ci0) * kk;
        for ky in 0..g.k {
            for kx in 0..g.k {
                let at = gp.add((y + p2 - ky) * wp + x + p2 - kx);
                let r = r0 + ky * g.k + kx;
                let mut c = [_mm256_setzero_ps(); CT];
                for co in 0..g.co {
                    let gv = _mm256_loadu_ps(at.add(co * gplane));
                    let w = wk.as_ptr().add(co * k + r);
                    for (j, cj) in c.iter_mut().enumerate() {
                        *cj = _mm256_fmadd_ps(gv, _mm256_set1_ps(*w.add(j * kk)), *cj);
                    }
                }
                for (dj, &cj) in d.iter_mut().zip(&c) {
                    *dj = _mm256_add_ps(*dj, cj);
                }
            }
        }
        for (j, &dj) in d.iter().enumerate() {
            _mm256_storeu_ps(d0.add(j * plane), dj);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_grad_frame(g: &Geometry, wk: &[f32], gp: *const f32, dx: *mut f32) {
        let xv = g.w / 8 * 8;
        for t in 0..g.kt {
            let mut ci0 = 0;
            while ci0 < g.c {
                let ct = (g.c - ci0).min(4);
                for y in 0..g.h {
                    let mut x = 0;
                    while x < xv {
                        match ct {
                            1 => grad_tile::<1>(g, wk, gp, dx, t, ci0, y, x),
                            2 => grad_tile::<2>(g, wk, gp, dx, t, ci0, y, x),
                            3 => grad_tile::<3>(g, wk, gp, dx, t, ci0, y, x),
                            _ => grad_tile::<4>(g, wk, gp, dx, t, ci0, y, x),
                        }
                        x += 8;
                    }
                }
                ci0 += ct;
            }
        }
        if xv < g.w {
            // The last `W mod 8` pixels of every row, scalar, same order.
            super::input_grad_scalar(g, wk, gp, dx, xv);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::conv::CpuFrameConv;
    use super::*;
    use candle_core::{Device, Tensor};

    fn bits(t: &Tensor) -> Vec<u32> {
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v.into_iter().map(f32::to_bits).collect()
    }

    /// (C, C_out, k_t, k, pad, H, W): widths with 16-, 8- and scalar tails, 1×1 and 3×3 taps.
    const SHAPES: [(usize, usize, usize, usize, usize, usize, usize); 4] = [
        (3, 8, 3, 3, 1, 9, 21),
        (8, 8, 3, 3, 1, 6, 19),
        (16, 16, 1, 3, 1, 5, 17),
        (8, 16, 1, 1, 0, 4, 11),
    ];

    /// The direct forward equals im2col + GEMM bit for bit, with and without a fused residual
    /// and with the frames split over two parts (the causal cache's layout).
    #[test]
    fn direct_forward_is_bit_identical_to_im2col_gemm() {
        // Without AVX2 + FMA the direct kernels do not run: nothing to compare.
        if !kernels_available() {
            return;
        }
        let dev = Device::Cpu;
        for (c, co, kt, k, pad, h, w) in SHAPES {
            let g = Geometry {
                c,
                co,
                kt,
                k,
                pad,
                h,
                w,
            };
            assert!(g.direct(1, k, k), "{g:?} should take the direct kernel");
            let x = Tensor::randn(0f32, 1., (2, kt + 3, c, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 0.3, (co, c, kt, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., co, &dev).unwrap();
            let direct = CpuFrameConv::new(&wt, &bias, 1, pad).unwrap().unwrap();
            let gemm = direct.clone().with_direct(false);
            let res = Tensor::randn(0f32, 1., (2, 4, co, h, w), &dev).unwrap();
            let (a, b) = (x.narrow(1, 0, 2).unwrap(), x.narrow(1, 2, kt + 1).unwrap());
            for (parts, r) in [
                (vec![&x], None),
                (vec![&x], Some(&res)),
                (vec![&a, &b], Some(&res)),
            ] {
                let yd = direct.forward_parts(&parts, r).unwrap();
                let yg = gemm.forward_parts(&parts, r).unwrap();
                assert_eq!(yd.dims(), yg.dims());
                assert!(
                    bits(&yd) == bits(&yg),
                    "{g:?}: direct forward differs from GEMM"
                );
            }
        }
    }

    /// The ∂W depth block is offered on the machine it was derived for, and nowhere unsafe.
    #[test]
    fn weight_grad_block_follows_the_gemm_kernel() {
        let g = Geometry {
            c: 8,
            co: 8,
            kt: 3,
            k: 3,
            pad: 1,
            h: 64,
            w: 64,
        };
        #[cfg(target_arch = "x86_64")]
        if simd::gemm_runs_avx2() {
            let block = weight_grad_block(&g, 1, 3, 3).expect("AVX2 machine: direct ∂W");
            assert!((512..=64 * 64).contains(&block), "{block}");
        }
        // Channels not in whole vectors, strided convs and tiny products keep the GEMM.
        assert!(weight_grad_block(&Geometry { co: 3, ..g }, 1, 3, 3).is_none());
        assert!(weight_grad_block(&g, 2, 3, 3).is_none());
        let small = Geometry {
            c: 1,
            co: 8,
            kt: 1,
            k: 1,
            pad: 0,
            h: 4,
            w: 4,
        };
        assert!(weight_grad_block(&small, 1, 1, 1).is_none());
    }
}
