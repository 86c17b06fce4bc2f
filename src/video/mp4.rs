//! H.264 MP4 writing (openh264 encoder + the `mp4` muxer) and the size and rate of a written
//! track; reading frames back is [`super::decode`]'s. The encoder emits Annex-B NAL units; MP4
//! wants SPS/PPS in the `avcC` box and length-prefixed (AVCC) samples ([`super::avc`]).

use super::avc::split_annex_b;
use crate::{Error, Result};
use image::RgbImage;
use openh264::encoder::{
    Encoder, EncoderConfig, FrameRate, IntraFramePeriod, QpRange, RateControlMode,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;
use std::path::Path;

/// MP4 track timescale (ticks per second), the common choice for video.
const TRACK_TIMESCALE: u32 = 90_000;
const MOVIE_TIMESCALE: u32 = 1_000;
/// Quantiser range: visually lossless for 256x256 previews at a few hundred kB per clip.
const QP_MIN: u8 = 12;
const QP_MAX: u8 = 26;
/// A keyframe every this many seconds so players can seek.
const KEYFRAME_SECONDS: f64 = 2.0;
const NAL_SPS: u8 = 7;
const NAL_PPS: u8 = 8;
const NAL_IDR: u8 = 5;

/// What [`mp4_info`] reports.
#[derive(Debug, Clone, PartialEq)]
pub struct Mp4Info {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub fps: f64,
}

fn h264_err(e: openh264::Error) -> Error {
    Error::msg(format!("H.264: {e}"))
}

fn mp4_err(path: &Path, e: ::mp4::Error) -> Error {
    Error::msg(format!("{}: MP4: {e}", path.display()))
}

/// Pads odd sizes by one replicated row/column (4:2:0 needs even dimensions).
fn even_frame(img: &RgbImage) -> RgbImage {
    let (w, h) = img.dimensions();
    let (ew, eh) = (w + w % 2, h + h % 2);
    if (ew, eh) == (w, h) {
        return img.clone();
    }
    RgbImage::from_fn(ew, eh, |x, y| *img.get_pixel(x.min(w - 1), y.min(h - 1)))
}

/// Encodes `frames` (all the same size) as an H.264 MP4 at `fps` frames per second.
pub fn write_mp4(path: &Path, frames: &[RgbImage], fps: f64) -> Result<()> {
    if frames.is_empty() {
        return Err(Error::msg(format!(
            "{}: no frames to write",
            path.display()
        )));
    }
    if !(fps > 0.0 && fps <= 240.0) {
        return Err(Error::msg(format!(
            "fps {fps}: expected a value in (0, 240]"
        )));
    }
    let (w0, h0) = frames[0].dimensions();
    if let Some((i, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.dimensions() != (w0, h0))
    {
        return Err(Error::msg(format!(
            "frame {i} is {}x{}, frame 0 is {w0}x{h0}: all frames must have one size",
            f.width(),
            f.height()
        )));
    }
    let (w, h) = (w0 + w0 % 2, h0 + h0 % 2);
    let config = EncoderConfig::new()
        .max_frame_rate(FrameRate::from_hz(fps as f32))
        .rate_control_mode(RateControlMode::Quality)
        // openh264 skips frames it cannot fit its rate budget (noisy imagined frames do), which
        // would leave empty samples that no decoder turns into pictures.
        .skip_frames(false)
        .qp(QpRange::new(QP_MIN, QP_MAX))
        .intra_frame_period(IntraFramePeriod::from_num_frames(
            (fps * KEYFRAME_SECONDS).ceil().max(1.0) as u32,
        ));
    let mut enc = Encoder::with_api_config(OpenH264API::from_source(), config).map_err(h264_err)?;

    let mut sps: Option<Vec<u8>> = None;
    let mut pps: Option<Vec<u8>> = None;
    let mut samples: Vec<(Vec<u8>, bool)> = Vec::with_capacity(frames.len());
    for f in frames {
        let f = even_frame(f);
        let yuv =
            YUVBuffer::from_rgb8_source(RgbSliceU8::new(f.as_raw(), (w as usize, h as usize)));
        let bs = enc.encode(&yuv).map_err(h264_err)?.to_vec();
        let mut avcc = Vec::with_capacity(bs.len());
        let mut sync = false;
        for nal in split_annex_b(&bs) {
            match nal[0] & 0x1f {
                NAL_SPS => {
                    sps.get_or_insert_with(|| nal.to_vec());
                }
                NAL_PPS => {
                    pps.get_or_insert_with(|| nal.to_vec());
                }
                t => {
                    sync |= t == NAL_IDR;
                    avcc.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                    avcc.extend_from_slice(nal);
                }
            }
        }
        if avcc.is_empty() {
            return Err(Error::msg(format!(
                "H.264 encoder produced no picture for frame {} of {}",
                samples.len(),
                frames.len()
            )));
        }
        samples.push((avcc, sync));
    }
    let (sps, pps) = match (sps, pps) {
        (Some(s), Some(p)) => (s, p),
        _ => return Err(Error::msg("H.264 encoder produced no SPS/PPS")),
    };

    crate::util::fs::write_atomic_with(path, |tmp| {
        let file = std::fs::File::create(tmp).map_err(|e| Error::io(tmp, e))?;
        mux_h264(file, path, (w, h), fps, sps, pps, samples)
    })
}

/// Muxes length-prefixed H.264 samples into an MP4 with one video track.
fn mux_h264(
    file: std::fs::File,
    path: &Path,
    (w, h): (u32, u32),
    fps: f64,
    sps: Vec<u8>,
    pps: Vec<u8>,
    samples: Vec<(Vec<u8>, bool)>,
) -> Result<()> {
    let mp4_config = ::mp4::Mp4Config {
        major_brand: "isom".parse().expect("fourcc"),
        minor_version: 512,
        compatible_brands: ["isom", "iso2", "avc1", "mp41"]
            .iter()
            .map(|b| b.parse().expect("fourcc"))
            .collect(),
        timescale: MOVIE_TIMESCALE,
    };
    let mut writer = ::mp4::Mp4Writer::write_start(std::io::BufWriter::new(file), &mp4_config)
        .map_err(|e| mp4_err(path, e))?;
    writer
        .add_track(&::mp4::TrackConfig {
            track_type: ::mp4::TrackType::Video,
            timescale: TRACK_TIMESCALE,
            language: "und".into(),
            media_conf: ::mp4::MediaConfig::AvcConfig(::mp4::AvcConfig {
                width: w as u16,
                height: h as u16,
                seq_param_set: sps,
                pic_param_set: pps,
            }),
        })
        .map_err(|e| mp4_err(path, e))?;
    let ticks = |i: usize| (i as f64 * TRACK_TIMESCALE as f64 / fps).round() as u64;
    for (i, (bytes, is_sync)) in samples.into_iter().enumerate() {
        let sample = ::mp4::Mp4Sample {
            start_time: ticks(i),
            duration: (ticks(i + 1) - ticks(i)) as u32,
            rendering_offset: 0,
            is_sync,
            bytes: bytes::Bytes::from(bytes),
        };
        writer
            .write_sample(1, &sample)
            .map_err(|e| mp4_err(path, e))?;
    }
    writer.write_end().map_err(|e| mp4_err(path, e))?;
    use std::io::Write;
    writer.into_writer().flush().map_err(|e| Error::io(path, e))
}

fn open_video_track(
    path: &Path,
) -> Result<(::mp4::Mp4Reader<std::io::BufReader<std::fs::File>>, u32)> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let size = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let reader = ::mp4::Mp4Reader::read_header(std::io::BufReader::new(f), size)
        .map_err(|e| mp4_err(path, e))?;
    let track = reader
        .tracks()
        .iter()
        .find(|(_, t)| t.media_type().ok() == Some(::mp4::MediaType::H264))
        .map(|(id, _)| *id)
        .ok_or_else(|| Error::msg(format!("{}: no H.264 video track", path.display())))?;
    Ok((reader, track))
}

/// Size, frame count and frame rate of the H.264 track of an MP4 file.
pub fn mp4_info(path: &Path) -> Result<Mp4Info> {
    let (reader, id) = open_video_track(path)?;
    let t = &reader.tracks()[&id];
    Ok(Mp4Info {
        width: t.width() as u32,
        height: t.height() as u32,
        frames: t.sample_count(),
        fps: t.frame_rate(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
        let mse: f64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
            .sum::<f64>()
            / a.as_raw().len() as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
    }

    fn moving_gradient(n: usize, w: u32, h: u32) -> Vec<RgbImage> {
        (0..n)
            .map(|t| {
                RgbImage::from_fn(w, h, |x, y| {
                    let s = (x + 2 * t as u32) as f32 / (w + 2 * n as u32) as f32;
                    image::Rgb([
                        (s * 220.0) as u8,
                        (y * 200 / h) as u8 + 20,
                        (100 + 8 * t as u32) as u8,
                    ])
                })
            })
            .collect()
    }

    #[test]
    fn mp4_roundtrip_keeps_frames_size_and_rate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("clip.mp4");
        let frames = moving_gradient(13, 64, 48);
        write_mp4(&path, &frames, 8.0).unwrap();
        let info = mp4_info(&path).unwrap();
        assert_eq!((info.width, info.height, info.frames), (64, 48, 13));
        assert!((info.fps - 8.0).abs() < 0.01, "fps {}", info.fps);
        let back = crate::video::read_mp4_frames(&path).unwrap();
        assert_eq!(back.len(), 13);
        let worst = frames
            .iter()
            .zip(&back)
            .map(|(a, b)| psnr(a, b))
            .fold(f64::INFINITY, f64::min);
        assert!(worst > 32.0, "worst-frame PSNR {worst:.1} dB too low");
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn odd_sizes_are_padded_and_bad_input_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd.mp4");
        write_mp4(&path, &moving_gradient(3, 33, 17), 3.0).unwrap();
        let info = mp4_info(&path).unwrap();
        assert_eq!((info.width, info.height), (34, 18));
        assert!(write_mp4(&path, &[], 8.0)
            .unwrap_err()
            .to_string()
            .contains("no frames"));
        let mixed = vec![RgbImage::new(8, 8), RgbImage::new(10, 8)];
        assert!(write_mp4(&path, &mixed, 8.0)
            .unwrap_err()
            .to_string()
            .contains("frame 1 is 10x8"));
        assert!(write_mp4(&path, &moving_gradient(1, 8, 8), 0.0).is_err());
    }
}
