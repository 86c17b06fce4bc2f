//! Video and image output: decoded VAE frames to RGB, H.264 MP4 files, PNG frames and contact
//! sheets with captions. Every file is written to a temporary name and renamed, so an
//! interrupted run never leaves a half-written file under the final name.

#[cfg(feature = "av1")]
mod av1;
mod avc;
pub mod chart;
pub mod decode;
mod mp4;
mod sheet;
mod yuv;

pub use self::mp4::{mp4_info, write_mp4, Mp4Info};
pub use decode::read_mp4_frames;
pub use sheet::{contact_sheet, draw_text, side_by_side, ContactSheet, GLYPH_PX};

use crate::{Error, Result};
use candle_core::{DType, Tensor};
use image::RgbImage;
use std::path::{Path, PathBuf};

/// Converts a decoded clip `[3, T, H, W]` (or `[1, 3, T, H, W]`) in [-1, 1] to RGB frames.
///
/// Mirrors the released `save_video_as_grid_and_mp4`: `clamp((x + 1) / 2, 0, 1) * 255`, then
/// truncation to u8.
pub fn frames_from_tensor(video: &Tensor) -> Result<Vec<RgbImage>> {
    let video = match video.rank() {
        5 if video.dim(0)? == 1 => video.squeeze(0)?,
        4 => video.clone(),
        _ => {
            return Err(Error::msg(format!(
                "expected a decoded clip [3, T, H, W] or [1, 3, T, H, W], got {:?}",
                video.dims()
            )))
        }
    };
    let (c, t, h, w) = video.dims4()?;
    if c != 3 {
        return Err(Error::msg(format!(
            "expected 3 colour channels, got {c} (shape {:?})",
            video.dims()
        )));
    }
    let v = ((video.to_dtype(DType::F32)? + 1.0)? / 2.0)?.clamp(0f32, 1f32)?;
    let v = (v * 255.0)?.permute((1, 2, 3, 0))?.contiguous()?; // T, H, W, C
    let data = v.flatten_all()?.to_vec1::<f32>()?;
    let per = h * w * 3;
    (0..t)
        .map(|i| {
            let px: Vec<u8> = data[i * per..(i + 1) * per]
                .iter()
                .map(|x| *x as u8)
                .collect();
            RgbImage::from_raw(w as u32, h as u32, px)
                .ok_or_else(|| Error::msg("frame buffer size mismatch"))
        })
        .collect()
}

/// Encodes one image as PNG bytes.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::msg(format!("PNG encoding failed: {e}")))?;
    Ok(buf.into_inner())
}

/// Saves an image as PNG (atomically).
pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    crate::util::fs::write_atomic(path, &png_bytes(img)?)
}

/// Writes `frame_000.png`, `frame_001.png`, ... into `dir` (created if needed).
pub fn write_pngs(frames: &[RgbImage], dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let p = dir.join(format!("frame_{i:03}.png"));
            save_png(f, &p)?;
            Ok(p)
        })
        .collect()
}

/// Loads a directory of PNG/JPEG frames in name order, or the frames of an MP4 file.
pub fn load_frames(path: &Path) -> Result<Vec<RgbImage>> {
    if path.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(Error::msg(format!(
                "{}: no .png/.jpg frames in this directory",
                path.display()
            )));
        }
        return files
            .iter()
            .map(|f| {
                image::open(f)
                    .map(|i| i.to_rgb8())
                    .map_err(|e| Error::msg(format!("{}: cannot decode image: {e}", f.display())))
            })
            .collect();
    }
    read_mp4_frames(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn tensor_to_frames_maps_range_and_layout() {
        // Channel 0 = -1 (-> 0), channel 1 = 1 (-> 255), channel 2 = 0 (-> 127), 2 frames 2x3.
        let r = Tensor::full(-1f32, (1, 2, 2, 3), &Device::Cpu).unwrap();
        let g = Tensor::full(1f32, (1, 2, 2, 3), &Device::Cpu).unwrap();
        let b = Tensor::zeros((1, 2, 2, 3), DType::F32, &Device::Cpu).unwrap();
        let v = Tensor::cat(&[r, g, b], 0).unwrap();
        let frames = frames_from_tensor(&v).unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].dimensions(), (3, 2));
        assert_eq!(frames[1].get_pixel(2, 1).0, [0, 255, 127]);
        let bad = Tensor::zeros((4, 2, 2, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(frames_from_tensor(&bad)
            .unwrap_err()
            .to_string()
            .contains("3 colour channels"));
    }
}
