//! Image decoding (JPEG/PNG by magic) and the released code's resize: aspect-preserving
//! antialiased bicubic resize that covers the target, then a center crop, then `x*2-1`.
//!
//! Mirrors `resize_for_rectangle_crop(..., reshape_mode="center")` of the released VideoVLA /
//! CogVideoX code on a `[0,1]` float tensor: torchvision `resize(BICUBIC, antialias=True)`
//! (PIL-style separable AA kernel, a = -0.5, float math, no clamping), crop at
//! `((h-th)//2, (w-tw)//2)`.

use super::rlds::{sniff_image, ImageFormat};
use crate::{Error, Result};

/// An 8-bit RGB image, row-major HWC.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// Decodes JPEG or PNG bytes (format sniffed from the magic bytes) to RGB8.
pub fn decode_rgb(bytes: &[u8]) -> Result<Rgb8> {
    let fmt = match sniff_image(bytes) {
        ImageFormat::Jpeg => return decode_jpeg(bytes),
        ImageFormat::Ppm => return decode_ppm(bytes),
        ImageFormat::Png => image::ImageFormat::Png,
        ImageFormat::Unknown => {
            return Err(Error::msg(format!(
                "image of {} bytes is neither JPEG nor PNG (first bytes {:02x?})",
                bytes.len(),
                &bytes[..bytes.len().min(4)]
            )))
        }
    };
    let img = image::load_from_memory_with_format(bytes, fmt)
        .map_err(|e| Error::msg(format!("cannot decode {fmt:?} image: {e}")))?
        .into_rgb8();
    Ok(Rgb8 {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

/// `P6\n{w} {h}\n255\n` + RGB8 rows, as [`encode_ppm`] writes it.
pub fn encode_ppm(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    let mut out = format!("P6\n{width} {height}\n255\n").into_bytes();
    out.extend_from_slice(rgb);
    out
}

/// Reads what [`encode_ppm`] writes (a header and a copy: decoded video frames are handed on
/// this way so windows do not pay an image-codec round trip per frame).
fn decode_ppm(bytes: &[u8]) -> Result<Rgb8> {
    let bad = || Error::msg(format!("malformed PPM image of {} bytes", bytes.len()));
    let mut fields = Vec::with_capacity(4);
    let mut at = 0;
    while fields.len() < 4 {
        let end = at
            + bytes[at..]
                .iter()
                .position(|c| c.is_ascii_whitespace())
                .ok_or_else(bad)?;
        fields.push(std::str::from_utf8(&bytes[at..end]).map_err(|_| bad())?);
        at = end + 1;
    }
    let num = |s: &str| s.parse::<usize>().map_err(|_| bad());
    let (w, h) = (num(fields[1])?, num(fields[2])?);
    if fields[0] != "P6" || fields[3] != "255" || bytes.len() - at != w * h * 3 {
        return Err(bad());
    }
    Ok(Rgb8 {
        width: w,
        height: h,
        data: bytes[at..].to_vec(),
    })
}

/// Refuses a JPEG that stops before its end-of-image marker. Decoders fill the missing scan
/// with grey and report success; a truncated PNG fails on its CRC, a truncated JPEG must be
/// caught here. Walks the marker segments to the first start-of-scan, then looks for EOI
/// (`FF D9`) after it (entropy-coded data cannot contain it: `FF` is stuffed as `FF 00`).
pub fn check_jpeg_complete(bytes: &[u8]) -> Result<()> {
    let truncated =
        |why: &str| Error::msg(format!("truncated JPEG of {} bytes: {why}", bytes.len()));
    if bytes.len() < 4 || bytes[..2] != [0xFF, 0xD8] {
        return Err(truncated("no start-of-image marker"));
    }
    let mut at = 2usize;
    loop {
        // Markers may be padded with extra FF bytes.
        while bytes.get(at) == Some(&0xFF) && bytes.get(at + 1) == Some(&0xFF) {
            at += 1;
        }
        let (Some(&0xFF), Some(&marker)) = (bytes.get(at), bytes.get(at + 1)) else {
            return Err(truncated("it ends inside its headers"));
        };
        if marker == 0xD9 {
            return Err(truncated("end-of-image before any scan"));
        }
        let len = match bytes.get(at + 2..at + 4) {
            Some(l) => usize::from(u16::from_be_bytes([l[0], l[1]])),
            None => return Err(truncated("it ends inside its headers")),
        };
        at += 2 + len;
        if marker == 0xDA {
            break;
        }
    }
    let scan = bytes.get(at..).unwrap_or_default();
    if scan.windows(2).any(|w| w == [0xFF, 0xD9]) {
        Ok(())
    } else {
        Err(truncated(
            "the scan data stops before the end-of-image marker",
        ))
    }
}

/// JPEG via `jpeg-decoder` (libjpeg-style h2v2 fancy upsampling, as TF's `decode_jpeg`).
fn decode_jpeg(bytes: &[u8]) -> Result<Rgb8> {
    use jpeg_decoder::PixelFormat;
    check_jpeg_complete(bytes)?;
    let mut d = jpeg_decoder::Decoder::new(bytes);
    let px = d
        .decode()
        .map_err(|e| Error::msg(format!("cannot decode JPEG of {} bytes: {e}", bytes.len())))?;
    let info = d
        .info()
        .ok_or_else(|| Error::msg("JPEG without a frame header"))?;
    let (width, height) = (usize::from(info.width), usize::from(info.height));
    let data = match info.pixel_format {
        PixelFormat::RGB24 => px,
        PixelFormat::L8 => px.iter().flat_map(|&g| [g, g, g]).collect(),
        PixelFormat::L16 => px
            .chunks_exact(2)
            .flat_map(|g| [g[0], g[0], g[0]])
            .collect(),
        PixelFormat::CMYK32 => px
            .chunks_exact(4)
            .flat_map(|p| {
                let k = u16::from(p[3]);
                [0, 1, 2].map(|c| ((u16::from(p[c]) * k) / 255) as u8)
            })
            .collect(),
    };
    Ok(Rgb8 {
        width,
        height,
        data,
    })
}

/// Bicubic kernel with a = -0.5 (PIL / torchvision antialias path).
fn cubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Bicubic support radius before scaling.
const CUBIC_SUPPORT: f64 = 2.0;

/// Per output index: first input index and normalised weights (PIL `precompute_coeffs`).
fn coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = CUBIC_SUPPORT * filterscale;
    (0..out_size)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5).floor().max(0.0)) as usize;
            let xmax = ((center + support + 0.5).floor() as usize).min(in_size);
            let mut w: Vec<f64> = (xmin..xmax)
                .map(|j| cubic((j as f64 - center + 0.5) / filterscale))
                .collect();
            let s: f64 = w.iter().sum();
            if s != 0.0 {
                w.iter_mut().for_each(|x| *x /= s);
            }
            (xmin, w.into_iter().map(|x| x as f32).collect())
        })
        .collect()
}

/// The size `resize_for_rectangle_crop` resizes to before cropping to `(th, tw)`.
pub fn cover_size(h: usize, w: usize, th: usize, tw: usize) -> (usize, usize) {
    if w as f64 / h as f64 > tw as f64 / th as f64 {
        (th, w * th / h)
    } else {
        (h * tw / w, tw)
    }
}

/// Resizes to cover `(th, tw)` and center-crops; returns CHW f32 in `[-1, 1]` (unclamped
/// bicubic overshoot kept, as torchvision's float path does).
pub fn resize_cover_crop(img: &Rgb8, th: usize, tw: usize) -> Vec<f32> {
    let (h, w) = (img.height, img.width);
    let (nh, nw) = cover_size(h, w, th, tw);
    let top = (nh - th) / 2;
    let left = (nw - tw) / 2;
    // Only the output columns/rows that survive the crop are computed.
    let cx = coeffs(w, nw);
    let cy = coeffs(h, nh);
    let cx = &cx[left..left + tw];
    let cy = &cy[top..top + th];
    // Horizontal pass over every input row: [h][tw][3] in [0,1].
    let mut tmp = vec![0f32; h * tw * 3];
    for y in 0..h {
        let row = &img.data[y * w * 3..(y + 1) * w * 3];
        for (ox, (x0, ws)) in cx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (k, &wt) in ws.iter().enumerate() {
                let p = &row[(x0 + k) * 3..(x0 + k) * 3 + 3];
                for c in 0..3 {
                    acc[c] += wt * (f32::from(p[c]) / 255.0);
                }
            }
            tmp[(y * tw + ox) * 3..(y * tw + ox) * 3 + 3].copy_from_slice(&acc);
        }
    }
    // Vertical pass into CHW, then x*2-1.
    let mut out = vec![0f32; 3 * th * tw];
    for (oy, (y0, ws)) in cy.iter().enumerate() {
        for ox in 0..tw {
            let mut acc = [0f32; 3];
            for (k, &wt) in ws.iter().enumerate() {
                let p = &tmp[((y0 + k) * tw + ox) * 3..((y0 + k) * tw + ox) * 3 + 3];
                for c in 0..3 {
                    acc[c] += wt * p[c];
                }
            }
            for c in 0..3 {
                out[(c * th + oy) * tw + ox] = acc[c] * 2.0 - 1.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cover_sizes_match_released_rule() {
        assert_eq!(cover_size(256, 320, 256, 256), (256, 320));
        assert_eq!(cover_size(480, 640, 256, 256), (256, 341));
        assert_eq!(cover_size(640, 480, 256, 256), (341, 256));
    }

    #[test]
    fn truncated_jpegs_are_refused() {
        let img =
            image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([x as u8 * 8, y as u8 * 10, 99]));
        let mut jpg = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut jpg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        check_jpeg_complete(&jpg).unwrap();
        let d = decode_rgb(&jpg).unwrap();
        assert_eq!((d.width, d.height), (32, 24));
        for cut in [jpg.len() - 2, jpg.len() / 2, 100] {
            let e = decode_rgb(&jpg[..cut]).unwrap_err().to_string();
            assert!(e.contains("truncated JPEG"), "cut at {cut}: {e}");
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = Rgb8 {
            width: 40,
            height: 30,
            data: vec![51; 40 * 30 * 3],
        };
        let out = resize_cover_crop(&img, 16, 16);
        assert_eq!(out.len(), 3 * 16 * 16);
        for v in out {
            assert!((v - (0.2 * 2.0 - 1.0)).abs() < 1e-5, "{v}");
        }
    }
}
