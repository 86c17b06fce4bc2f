//! Decoding frames of an MP4 video track by presentation index, for LeRobot video features.
//!
//! Demuxing is the `mp4` crate's (sample tables read from `stbl` without touching sample data);
//! H.264 is decoded by `openh264` (Cisco's decoder, bundled C source: Baseline, Main and High
//! profile progressive streams, as libx264 writes them for LeRobot `vcodec="h264"`). Frames are
//! addressed by their *presentation* rank k (0-based; the k-th frame a player shows), which for a
//! constant-rate LeRobot video is `round(t · fps)` of a video time `t` in seconds.
//!
//! A request for frames `[a, b]` decodes only the closed GOPs that hold them: from the last sync
//! sample at or before the first needed sample to the sample before the next sync sample after
//! the last one (so B-frame reordering inside the GOP is resolved), then maps the decoder's
//! output (presentation order) back to ranks.
//!
//! AV1 (`av01`, LeRobot's default `libsvtav1`) is not decoded by this build: it is reported with
//! the re-encoding command instead (see [`VideoCodec`]).

use super::mp4::{avcc_to_annex_b, parameter_sets_annex_b};
use crate::{Error, Result};
use image::RgbImage;
use std::path::Path;

/// Codec of an MP4 video track, from its sample entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VideoCodec {
    H264,
    Av1,
    Other(String),
}

/// The advice printed for a video this build cannot decode.
pub const REENCODE_HINT: &str =
    "re-encode it to H.264, e.g. `ffmpeg -i IN.mp4 -c:v libx264 -pix_fmt yuv420p -g 2 \
     OUT.mp4`, or record with LeRobot `vcodec=\"h264\"`";

fn mp4_err(path: &Path, e: ::mp4::Error) -> Error {
    Error::msg(format!("{}: mp4: {e}", path.display()))
}

fn h264_err(path: &Path, e: openh264::Error) -> Error {
    Error::msg(format!("{}: H.264 decode: {e}", path.display()))
}

/// The sample entry fourcc of the first video track (`avc1`, `av01`, `hvc1`, ...), read from the
/// raw `stsd` box so that codecs the `mp4` crate cannot parse are still named.
pub fn sniff_codec(path: &Path) -> Result<VideoCodec> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // The stsd box: size(4) 'stsd' version/flags(4) entry_count(4) then entry: size(4) fourcc(4).
    let pos = bytes.windows(4).position(|w| w == b"stsd").ok_or_else(|| {
        Error::msg(format!(
            "{}: no stsd box (not an MP4 video?)",
            path.display()
        ))
    })?;
    let at = pos + 4 + 4 + 4 + 4;
    let cc = bytes
        .get(at..at + 4)
        .ok_or_else(|| Error::msg(format!("{}: truncated stsd box", path.display())))?;
    Ok(match cc {
        b"avc1" | b"avc3" => VideoCodec::H264,
        b"av01" => VideoCodec::Av1,
        other => VideoCodec::Other(String::from_utf8_lossy(other).into_owned()),
    })
}

/// An opened H.264 MP4 track with its sample tables.
pub struct VideoTrack {
    path: std::path::PathBuf,
    reader: ::mp4::Mp4Reader<std::io::BufReader<std::fs::File>>,
    track: u32,
    /// 1-based sample ids in presentation order.
    presentation: Vec<u32>,
    /// 1-based sync sample ids, ascending.
    sync: Vec<u32>,
    head: Vec<u8>,
    pub width: u32,
    pub height: u32,
}

impl VideoTrack {
    pub fn open(path: &Path) -> Result<Self> {
        // Not H.264 (or not parseable by the `mp4` crate): name the codec from the raw `stsd`.
        let unsupported = |why: String| -> Error {
            match sniff_codec(path) {
                Ok(VideoCodec::Av1) => Error::msg(format!(
                    "{}: AV1 video: this build decodes H.264 only (no AV1 decoder is linked); {REENCODE_HINT}",
                    path.display()
                )),
                Ok(VideoCodec::Other(cc)) => Error::msg(format!(
                    "{}: `{cc}` video: this build decodes H.264 only; {REENCODE_HINT}",
                    path.display()
                )),
                Ok(VideoCodec::H264) | Err(_) => Error::msg(why),
            }
        };
        let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let size = f.metadata().map_err(|e| Error::io(path, e))?.len();
        let reader = ::mp4::Mp4Reader::read_header(std::io::BufReader::new(f), size)
            .map_err(|e| unsupported(mp4_err(path, e).to_string()))?;
        let (track, t) = reader
            .tracks()
            .iter()
            .find(|(_, t)| t.media_type().ok() == Some(::mp4::MediaType::H264))
            .map(|(id, t)| (*id, t))
            .ok_or_else(|| unsupported(format!("{}: no H.264 video track", path.display())))?;
        if !t.trafs.is_empty() {
            return Err(Error::msg(format!(
                "{}: fragmented MP4 is not supported",
                path.display()
            )));
        }
        let stbl = &t.trak.mdia.minf.stbl;
        let n = t.sample_count();
        // Decode times from stts, composition offsets from ctts.
        let mut dts = Vec::with_capacity(n as usize);
        let mut acc = 0i64;
        for e in &stbl.stts.entries {
            for _ in 0..e.sample_count {
                dts.push(acc);
                acc += i64::from(e.sample_delta);
            }
        }
        let mut cts = vec![0i64; dts.len()];
        if let Some(ctts) = &stbl.ctts {
            let mut i = 0;
            for e in &ctts.entries {
                for _ in 0..e.sample_count {
                    if i < cts.len() {
                        cts[i] = i64::from(e.sample_offset);
                    }
                    i += 1;
                }
            }
        }
        if dts.len() != n as usize {
            return Err(Error::msg(format!(
                "{}: stts lists {} samples, the track has {n}",
                path.display(),
                dts.len()
            )));
        }
        let mut presentation: Vec<u32> = (1..=n).collect();
        presentation.sort_by_key(|&s| (dts[s as usize - 1] + cts[s as usize - 1], s));
        let sync = match &stbl.stss {
            Some(s) => s.entries.clone(),
            None => (1..=n).collect(),
        };
        let head = parameter_sets_annex_b(t, path)?;
        let (width, height) = (u32::from(t.width()), u32::from(t.height()));
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            track,
            presentation,
            sync,
            head,
            width,
            height,
        })
    }

    /// Frames in the track.
    pub fn len(&self) -> usize {
        self.presentation.len()
    }

    pub fn is_empty(&self) -> bool {
        self.presentation.is_empty()
    }

    /// Frames with presentation ranks `first..=last`, decoded to RGB8.
    pub fn frames(&mut self, first: usize, last: usize) -> Result<Vec<RgbImage>> {
        let n = self.len();
        if first > last || last >= n {
            return Err(Error::msg(format!(
                "{}: frames {first}..={last} requested, the video has {n}",
                self.path.display()
            )));
        }
        let want = &self.presentation[first..=last];
        let lo = *want.iter().min().expect("non-empty");
        let hi = *want.iter().max().expect("non-empty");
        let start = self
            .sync
            .iter()
            .rev()
            .find(|&&s| s <= lo)
            .copied()
            .unwrap_or(1);
        let end = self
            .sync
            .iter()
            .find(|&&s| s > hi)
            .map_or(n as u32, |&s| s - 1);
        let mut dec = openh264::decoder::Decoder::new().map_err(|e| h264_err(&self.path, e))?;
        let mut out: Vec<RgbImage> = Vec::new();
        let push = |out: &mut Vec<RgbImage>, yuv: &openh264::decoder::DecodedYUV<'_>| {
            use openh264::formats::YUVSource;
            let (w, h) = yuv.dimensions();
            let (sy, su, sv) = yuv.strides();
            out.push(yuv420_to_rgb(
                yuv.y(),
                yuv.u(),
                yuv.v(),
                (w, h),
                (sy, su, sv),
            ));
        };
        for s in start..=end {
            let sample = self
                .reader
                .read_sample(self.track, s)
                .map_err(|e| mp4_err(&self.path, e))?
                .ok_or_else(|| {
                    Error::msg(format!("{}: sample {s} missing", self.path.display()))
                })?;
            let mut packet = if s == start {
                self.head.clone()
            } else {
                Vec::new()
            };
            avcc_to_annex_b(&sample.bytes, &mut packet, &self.path, s)?;
            if let Some(yuv) = dec.decode(&packet).map_err(|e| h264_err(&self.path, e))? {
                push(&mut out, &yuv);
            }
        }
        for yuv in dec.flush_remaining().map_err(|e| h264_err(&self.path, e))? {
            push(&mut out, &yuv);
        }
        // The decoded samples' presentation ranks, ascending = the decoder's output order.
        let mut ranks: Vec<usize> = (0..n)
            .filter(|&k| (start..=end).contains(&self.presentation[k]))
            .collect();
        ranks.sort_unstable();
        if ranks.len() != out.len() {
            return Err(Error::msg(format!(
                "{}: decoded {} frames from samples {start}..={end}, expected {} (a stream \
                 openh264 cannot decode? {REENCODE_HINT})",
                self.path.display(),
                out.len(),
                ranks.len()
            )));
        }
        let mut frames = Vec::with_capacity(last - first + 1);
        for k in first..=last {
            let j = ranks.binary_search(&k).expect("rank decoded");
            frames.push(out[j].clone());
        }
        Ok(frames)
    }
}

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
fn yuv420_to_rgb(
    y: &[u8],
    u: &[u8],
    v: &[u8],
    (w, h): (usize, usize),
    (sy, su, sv): (usize, usize, usize),
) -> RgbImage {
    let [vr, ug, vg, ub, yc] = YUV_COEFFS_Q13;
    let mulhi = |a: i32, b: i32| (a * b) >> 16;
    let mut rgb = vec![0u8; w * h * 3];
    for row in 0..h {
        for col in 0..w {
            let yy = mulhi((i32::from(y[row * sy + col]) << 3) - Y_OFFSET_Q3, yc);
            let cu = (i32::from(u[(row / 2) * su + col / 2]) << 3) - C_OFFSET_Q3;
            let cv = (i32::from(v[(row / 2) * sv + col / 2]) << 3) - C_OFFSET_Q3;
            let px = [
                yy + mulhi(cv, vr),
                yy - mulhi(cu, ug) - mulhi(cv, vg),
                yy + mulhi(cu, ub),
            ];
            let o = (row * w + col) * 3;
            for c in 0..3 {
                rgb[o + c] = px[c].clamp(0, 255) as u8;
            }
        }
    }
    RgbImage::from_raw(w as u32, h as u32, rgb).expect("buffer size")
}

/// Frames `first..=last` (presentation ranks) of the H.264 track of `path`.
pub fn decode_frames(path: &Path, first: usize, last: usize) -> Result<Vec<RgbImage>> {
    VideoTrack::open(path)?.frames(first, last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeks_decode_the_same_frames_as_a_full_decode() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.mp4");
        let frames: Vec<RgbImage> = (0..20)
            .map(|i| {
                RgbImage::from_fn(32, 16, |x, y| {
                    image::Rgb([(x * 8 + i * 5) as u8, (y * 16) as u8, (i * 12) as u8])
                })
            })
            .collect();
        // 8 fps: a keyframe every 2 s (16 frames) -> seeks start mid-file.
        crate::video::write_mp4(&p, &frames, 8.0).unwrap();
        assert_eq!(sniff_codec(&p).unwrap(), VideoCodec::H264);
        let mut t = VideoTrack::open(&p).unwrap();
        assert_eq!(t.len(), 20);
        let all = t.frames(0, 19).unwrap();
        // Same frames as the openh264 full decode of `read_mp4_frames` (up to the RGB converter).
        let full = crate::video::read_mp4_frames(&p).unwrap();
        for (a, b) in all.iter().zip(&full) {
            let d = a
                .as_raw()
                .iter()
                .zip(b.as_raw())
                .map(|(x, y)| x.abs_diff(*y))
                .max();
            assert!(d.unwrap() <= 3, "{d:?}");
        }
        for (a, b) in [(0, 0), (3, 7), (15, 19), (17, 17)] {
            let got = t.frames(a, b).unwrap();
            assert_eq!(got.len(), b - a + 1);
            for (k, g) in got.iter().enumerate() {
                assert_eq!(g, &all[a + k], "frame {}", a + k);
            }
        }
        assert!(t.frames(5, 20).is_err());
        let bad = dir.path().join("x.mp4");
        std::fs::write(&bad, b"\0\0\0\x10stsd\0\0\0\0\0\0\0\x01\0\0\0\x10av01").unwrap();
        assert_eq!(sniff_codec(&bad).unwrap(), VideoCodec::Av1);
        let e = VideoTrack::open(&bad).err().unwrap().to_string();
        assert!(e.contains("AV1") && e.contains("libx264"), "{e}");
    }
}
