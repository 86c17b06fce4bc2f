//! YUV 4:2:0 to RGB8 conversion shared by the H.264 and AV1 decoders.

use image::RgbImage;

/// BT.601 limited-range coefficients in 2^13 fixed point (R←V, G←U, G←V, B←U, and Y's
/// 255/219 gain), as FFmpeg's `sws_setColorspaceDetails` stores them for its x86 converters.
const YUV_COEFFS_Q13: [i32; 5] = [13075, 3209, 6660, 16525, 9539];
/// Luma black level and chroma zero, pre-shifted by 3 as in FFmpeg's `yOffset`/`uOffset`.
const Y_OFFSET_Q3: i32 = 16 << 3;
const C_OFFSET_Q3: i32 = 128 << 3;

/// YUV 4:2:0 → RGB8 as FFmpeg's unscaled `yuv420p → rgb24` converter on x86 (what PyAV's
/// `to_ndarray(format="rgb24")` and so LeRobot's decoders return): nearest chroma per 2×2 block,
/// BT.601 limited range, 16-bit `pmulhw` products ((a·b) >> 16 of values pre-shifted by 3 and
/// 2^13 coefficients), saturated. Measured on the LeRobot fixture: max |diff| 2, mean ≈ 0.6 levels
/// against PyAV (the exact SIMD rounding is not reproduced); openh264's own float converter
/// differs by mean ≈ 1.2.
pub(crate) fn yuv420_to_rgb(
    y: &[u8],
    u: &[u8],
    v: &[u8],
    (w, h): (usize, usize),
    (sy, su, sv): (usize, usize, usize),
) -> RgbImage {
    let [vr, ug, vg, ub, yc] = YUV_COEFFS_Q13;
    let mulhi = |a: i32, b: i32| (a * b) >> 16;
    let mut rgb = vec![0u8; w * h * 3];
    for (row, out) in rgb.chunks_exact_mut(w * 3).enumerate() {
        let yr = &y[row * sy..row * sy + w];
        let (ur, vr_) = (&u[(row / 2) * su..], &v[(row / 2) * sv..]);
        // Two luma samples share one chroma sample: its three terms are computed once.
        for (c, (ys, px)) in yr.chunks(2).zip(out.chunks_mut(6)).enumerate() {
            let cu = (i32::from(ur[c]) << 3) - C_OFFSET_Q3;
            let cv = (i32::from(vr_[c]) << 3) - C_OFFSET_Q3;
            let (dr, dg, db) = (mulhi(cv, vr), -mulhi(cu, ug) - mulhi(cv, vg), mulhi(cu, ub));
            for (&yv, o) in ys.iter().zip(px.chunks_exact_mut(3)) {
                let yy = mulhi((i32::from(yv) << 3) - Y_OFFSET_Q3, yc);
                o[0] = (yy + dr).clamp(0, 255) as u8;
                o[1] = (yy + dg).clamp(0, 255) as u8;
                o[2] = (yy + db).clamp(0, 255) as u8;
            }
        }
    }
    RgbImage::from_raw(w as u32, h as u32, rgb).expect("buffer size")
}
