//! Loading and preprocessing the observation image exactly like the released code: RGB, bicubic
//! resize to cover the model resolution, center crop, `x*2-1` (`resize_for_rectangle_crop`).

use crate::data::image::{resize_cover_crop, Rgb8};
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use std::path::Path;

/// Smallest side we accept: below this the resize would invent almost all of the pixels.
pub const MIN_SIDE: u32 = 16;
/// Largest image we decode (width x height), a guard against decompression bombs.
pub const MAX_PIXELS: u64 = 64 * 1024 * 1024;

/// Decodes an image file (PNG/JPEG, any bit depth or channel layout) to 8-bit RGB. Grayscale is
/// replicated, alpha dropped (as PIL `.convert("RGB")`), 16-bit scaled to 8-bit.
pub fn load_observation(path: &Path) -> Result<Rgb8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    let (w, h) = reader.into_dimensions().map_err(|e| {
        Error::msg(format!(
            "{}: not a readable PNG/JPEG image: {e}",
            path.display()
        ))
    })?;
    check_size(w, h).map_err(|m| Error::msg(format!("{}: {m}", path.display())))?;
    if bytes.starts_with(&[0xFF, 0xD8]) {
        crate::data::image::check_jpeg_complete(&bytes)
            .map_err(|e| Error::msg(format!("{}: {e}", path.display())))?;
    }
    let img = image::load_from_memory(&bytes)
        .map_err(|e| Error::msg(format!("{}: cannot decode image: {e}", path.display())))?;
    let rgb = img.to_rgb8();
    Ok(Rgb8 {
        width: rgb.width() as usize,
        height: rgb.height() as usize,
        data: rgb.into_raw(),
    })
}

/// Checks that an image is neither tiny nor huge.
pub fn check_size(w: u32, h: u32) -> std::result::Result<(), String> {
    if w < MIN_SIDE || h < MIN_SIDE {
        return Err(format!(
            "image is {w}x{h}; both sides must be at least {MIN_SIDE} pixels"
        ));
    }
    if (w as u64) * (h as u64) > MAX_PIXELS {
        return Err(format!(
            "image is {w}x{h} = {} pixels; the limit is {MAX_PIXELS}",
            w as u64 * h as u64
        ));
    }
    Ok(())
}

/// `[1, 3, 1, H, W]` in [-1, 1]: the observation as a one-frame clip for the VAE.
pub fn observation_tensor(img: &Rgb8, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    check_size(img.width as u32, img.height as u32).map_err(Error::msg)?;
    let chw = resize_cover_crop(img, h, w);
    Ok(Tensor::from_vec(chw, (1, 3, 1, h, w), dev)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, img: image::DynamicImage) -> std::path::PathBuf {
        let p = dir.join(name);
        img.save(&p).unwrap();
        p
    }

    #[test]
    fn odd_formats_become_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let g = write(
            dir.path(),
            "g.png",
            image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(
                20,
                30,
                image::Luma([77]),
            )),
        );
        let o = load_observation(&g).unwrap();
        assert_eq!((o.width, o.height), (20, 30));
        assert_eq!(&o.data[..3], &[77, 77, 77]);
        let rgba = image::RgbaImage::from_pixel(32, 32, image::Rgba([10, 20, 30, 0]));
        let o = load_observation(&write(
            dir.path(),
            "a.png",
            image::DynamicImage::ImageRgba8(rgba),
        ))
        .unwrap();
        assert_eq!(&o.data[..3], &[10, 20, 30]);
        let deep = image::ImageBuffer::<image::Rgb<u16>, _>::from_pixel(
            16,
            16,
            image::Rgb([65535u16, 0, 32896]),
        );
        let o = load_observation(&write(
            dir.path(),
            "d.png",
            image::DynamicImage::ImageRgb16(deep),
        ))
        .unwrap();
        assert_eq!(&o.data[..3], &[255, 0, 128]);
    }

    #[test]
    fn bad_images_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let tiny = write(
            dir.path(),
            "t.png",
            image::DynamicImage::ImageRgb8(image::RgbImage::new(4, 40)),
        );
        let e = load_observation(&tiny).unwrap_err().to_string();
        assert!(e.contains("4x40") && e.contains("at least 16"), "{e}");
        let junk = dir.path().join("j.png");
        std::fs::write(&junk, b"definitely not an image").unwrap();
        let e = load_observation(&junk).unwrap_err().to_string();
        assert!(e.contains("j.png"), "{e}");
        let jpg = write(
            dir.path(),
            "o.jpg",
            image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(
                32,
                32,
                image::Rgb([9, 99, 199]),
            )),
        );
        load_observation(&jpg).unwrap();
        let bytes = std::fs::read(&jpg).unwrap();
        let cut = dir.path().join("cut.jpg");
        // Cut inside the scan data (the headers are intact, so the size reads fine).
        std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
        let e = load_observation(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.jpg") && e.contains("truncated JPEG"), "{e}");
        let e = load_observation(&dir.path().join("missing.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.png"), "{e}");
    }
}
