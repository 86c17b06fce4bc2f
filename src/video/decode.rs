//! Decoding frames of an MP4 video track by presentation index, for LeRobot video features.
//!
//! Demuxing is the `mp4` crate's (sample tables read from `stbl` without touching sample data);
//! the codec is named by the track's sample entry, read from the raw `moov` box (the `mp4` crate
//! skips entries it does not know, such as `av01`). H.264 (`avc1`, LeRobot `vcodec="h264"`) is
//! decoded by `openh264` (Cisco's decoder: Baseline, Main and High profile progressive streams, as
//! libx264 writes them); AV1 (`av01`, LeRobot's default `libsvtav1`) by `rav1d` when the `av1`
//! feature is on (default; [`super::av1`]). Frames are addressed by their *presentation* rank k
//! (0-based; the k-th frame a player shows), which for a constant-rate LeRobot video is
//! `round(t · fps)` of a video time `t` in seconds.
//!
//! A request for frames `[a, b]` decodes only the closed GOPs that hold them: from the last sync
//! sample at or before the first needed sample to the sample before the next sync sample after
//! the last one (so B-frame reordering inside the GOP is resolved), then maps the decoder's
//! output (presentation order) back to ranks.

use super::avc::{avcc_to_annex_b, parameter_sets_annex_b};
use super::yuv::yuv420_to_rgb;
use crate::{Error, Result};
use image::RgbImage;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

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

/// Whether this build links an AV1 decoder (cargo feature `av1`).
pub const AV1_SUPPORTED: bool = cfg!(feature = "av1");

/// ISO-BMFF box header: 32-bit size + fourcc (then a 64-bit size when the first is 1).
const BOX_HEADER: usize = 8;
const LARGE_SIZE: usize = 8;
/// `VisualSampleEntry` fields before its child boxes (ISO/IEC 14496-12 §12.1.3): reserved(6)
/// data_reference_index(2) pre_defined/reserved(16) width(2) height(2) resolutions(8)
/// reserved(4) frame_count(2) compressorname(32) depth(2) pre_defined(2).
const VISUAL_SAMPLE_ENTRY_FIELDS: usize = 78;
/// Offset of `width` inside those fields.
const VISUAL_WIDTH_AT: usize = 24;
/// `stsd`: version/flags(4) entry_count(4) before the first entry.
const STSD_FIELDS: usize = 8;
/// `hdlr`: version/flags(4) pre_defined(4) before `handler_type`.
const HDLR_TYPE_AT: usize = 8;
/// Largest `moov` read into memory (sample tables of hours of video are a few MB).
const MAX_MOOV_BYTES: u64 = 256 << 20;

fn mp4_err(path: &Path, e: ::mp4::Error) -> Error {
    Error::msg(format!("{}: mp4: {e}", path.display()))
}

fn h264_err(path: &Path, e: openh264::Error) -> Error {
    Error::msg(format!("{}: H.264 decode: {e}", path.display()))
}

/// Child boxes of an ISO-BMFF payload: `(fourcc, payload)`; `None` on a malformed size.
fn boxes(mut b: &[u8]) -> Option<Vec<([u8; 4], &[u8])>> {
    let mut out = Vec::new();
    while b.len() >= BOX_HEADER {
        let size = u32::from_be_bytes(b[..4].try_into().ok()?) as usize;
        let cc: [u8; 4] = b[4..8].try_into().ok()?;
        let (head, size) = match size {
            0 => (BOX_HEADER, b.len()),
            1 => {
                let big = b.get(BOX_HEADER..BOX_HEADER + LARGE_SIZE)?;
                (
                    BOX_HEADER + LARGE_SIZE,
                    usize::try_from(u64::from_be_bytes(big.try_into().ok()?)).ok()?,
                )
            }
            s => (BOX_HEADER, s),
        };
        if size < head || size > b.len() {
            return None;
        }
        out.push((cc, &b[head..size]));
        b = &b[size..];
    }
    Some(out)
}

fn child<'a>(b: &'a [u8], cc: &[u8; 4]) -> Option<&'a [u8]> {
    boxes(b)?.into_iter().find(|(c, _)| c == cc).map(|(_, p)| p)
}

/// The payload of the top-level `moov` box, read without loading `mdat`.
fn read_moov(path: &Path) -> Result<Vec<u8>> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut at = 0u64;
    let bad = |why: String| Error::msg(format!("{}: not an MP4 file ({why})", path.display()));
    while at + BOX_HEADER as u64 <= len {
        let mut h = [0u8; BOX_HEADER + LARGE_SIZE];
        f.seek(SeekFrom::Start(at))
            .map_err(|e| Error::io(path, e))?;
        let n = (len - at).min(h.len() as u64) as usize;
        f.read_exact(&mut h[..n]).map_err(|e| Error::io(path, e))?;
        let (head, size) = match u32::from_be_bytes([h[0], h[1], h[2], h[3]]) {
            0 => (BOX_HEADER as u64, len - at),
            1 if n >= BOX_HEADER + LARGE_SIZE => (
                (BOX_HEADER + LARGE_SIZE) as u64,
                u64::from_be_bytes(h[8..16].try_into().expect("8 bytes")),
            ),
            s => (BOX_HEADER as u64, u64::from(s)),
        };
        if size < head || at + size > len {
            return Err(bad(format!(
                "box at offset {at} has size {size}, file is {len} bytes"
            )));
        }
        if &h[4..8] == b"moov" {
            if size - head > MAX_MOOV_BYTES {
                return Err(bad(format!("moov of {size} bytes")));
            }
            let mut moov = vec![0u8; (size - head) as usize];
            f.seek(SeekFrom::Start(at + head))
                .map_err(|e| Error::io(path, e))?;
            f.read_exact(&mut moov).map_err(|e| Error::io(path, e))?;
            return Ok(moov);
        }
        at += size;
    }
    Err(bad("no moov box".into()))
}

/// The first video track's sample entry, from the raw boxes.
#[derive(Debug, Clone)]
struct SampleEntry {
    fourcc: [u8; 4],
    width: u32,
    height: u32,
    /// Payload of the entry's `av1C` box (AV1 only).
    av1c: Option<Vec<u8>>,
}

fn video_sample_entry(path: &Path) -> Result<SampleEntry> {
    let moov = read_moov(path)?;
    let malformed = || Error::msg(format!("{}: malformed moov box", path.display()));
    for (cc, trak) in boxes(&moov).ok_or_else(malformed)? {
        if &cc != b"trak" {
            continue;
        }
        let Some(mdia) = child(trak, b"mdia") else {
            continue;
        };
        let is_video = child(mdia, b"hdlr")
            .and_then(|h| h.get(HDLR_TYPE_AT..HDLR_TYPE_AT + 4))
            .is_some_and(|t| t == b"vide");
        if !is_video {
            continue;
        }
        let stsd = child(mdia, b"minf")
            .and_then(|m| child(m, b"stbl"))
            .and_then(|s| child(s, b"stsd"))
            .ok_or_else(|| Error::msg(format!("{}: video track without stsd", path.display())))?;
        let (fourcc, entry) = stsd
            .get(STSD_FIELDS..)
            .and_then(boxes)
            .and_then(|e| e.into_iter().next())
            .ok_or_else(|| {
                Error::msg(format!("{}: empty stsd (no sample entry)", path.display()))
            })?;
        let dims = entry
            .get(VISUAL_WIDTH_AT..VISUAL_WIDTH_AT + 4)
            .ok_or_else(malformed)?;
        let av1c = entry
            .get(VISUAL_SAMPLE_ENTRY_FIELDS..)
            .and_then(|c| child(c, b"av1C"))
            .map(<[u8]>::to_vec);
        return Ok(SampleEntry {
            fourcc,
            width: u32::from(u16::from_be_bytes([dims[0], dims[1]])),
            height: u32::from(u16::from_be_bytes([dims[2], dims[3]])),
            av1c,
        });
    }
    Err(Error::msg(format!("{}: no video track", path.display())))
}

/// The sample entry fourcc of the first video track (`avc1`, `av01`, `hvc1`, ...).
pub fn sniff_codec(path: &Path) -> Result<VideoCodec> {
    Ok(codec_of(&video_sample_entry(path)?.fourcc))
}

fn codec_of(cc: &[u8; 4]) -> VideoCodec {
    match cc {
        b"avc1" | b"avc3" => VideoCodec::H264,
        b"av01" => VideoCodec::Av1,
        other => VideoCodec::Other(String::from_utf8_lossy(other).into_owned()),
    }
}

/// What the decoder needs besides the samples.
enum Codec {
    /// SPS + PPS in Annex-B form, sent before the first sample.
    H264 { head: Vec<u8> },
    /// The `av1C` config OBUs (a sequence header), sent before the first sample.
    #[cfg_attr(not(feature = "av1"), allow(dead_code))]
    Av1 { config_obus: Vec<u8> },
}

/// An opened H.264 or AV1 MP4 track with its sample tables.
pub struct VideoTrack {
    path: PathBuf,
    reader: ::mp4::Mp4Reader<std::io::BufReader<std::fs::File>>,
    track: u32,
    /// 1-based sample ids in presentation order.
    presentation: Vec<u32>,
    /// 1-based sync sample ids, ascending.
    sync: Vec<u32>,
    codec: Codec,
    pub width: u32,
    pub height: u32,
}

impl VideoTrack {
    pub fn open(path: &Path) -> Result<Self> {
        let entry = video_sample_entry(path)?;
        let kind = codec_of(&entry.fourcc);
        match &kind {
            VideoCodec::H264 => {}
            VideoCodec::Av1 if AV1_SUPPORTED => {}
            VideoCodec::Av1 => {
                return Err(Error::msg(format!(
                    "{}: AV1 video: this build has no AV1 decoder (built without the `av1` \
                     feature); rebuild with `--features av1`, or {REENCODE_HINT}",
                    path.display()
                )))
            }
            VideoCodec::Other(cc) => {
                return Err(Error::msg(format!(
                    "{}: `{cc}` video: this build decodes H.264 and AV1 only; {REENCODE_HINT}",
                    path.display()
                )))
            }
        }
        let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let size = f.metadata().map_err(|e| Error::io(path, e))?.len();
        let reader = ::mp4::Mp4Reader::read_header(std::io::BufReader::new(f), size)
            .map_err(|e| mp4_err(path, e))?;
        let (track, t) = reader
            .tracks()
            .iter()
            .find(|(_, t)| t.track_type().ok() == Some(::mp4::TrackType::Video))
            .map(|(id, t)| (*id, t))
            .ok_or_else(|| Error::msg(format!("{}: no video track", path.display())))?;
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
        let codec = match kind {
            VideoCodec::Av1 => {
                let av1c = entry.av1c.as_deref().ok_or_else(|| {
                    Error::msg(format!(
                        "{}: av01 sample entry without av1C box",
                        path.display()
                    ))
                })?;
                Codec::Av1 {
                    config_obus: av1c_config_obus(av1c, path)?.to_vec(),
                }
            }
            _ => Codec::H264 {
                head: parameter_sets_annex_b(t, path)?,
            },
        };
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            track,
            presentation,
            sync,
            codec,
            width: entry.width,
            height: entry.height,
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
        let mut out = match &self.codec {
            Codec::H264 { head } => {
                decode_h264(&mut self.reader, self.track, &self.path, head, start, end)?
            }
            #[cfg(feature = "av1")]
            Codec::Av1 { config_obus } => decode_av1(
                &mut self.reader,
                self.track,
                &self.path,
                config_obus,
                start,
                end,
            )?,
            #[cfg(not(feature = "av1"))]
            Codec::Av1 { .. } => unreachable!("refused by open without the av1 feature"),
        };
        // The decoded samples' presentation ranks, ascending = the decoder's output order.
        let mut ranks: Vec<usize> = (0..n)
            .filter(|&k| (start..=end).contains(&self.presentation[k]))
            .collect();
        ranks.sort_unstable();
        if ranks.len() != out.len() {
            return Err(Error::msg(format!(
                "{}: decoded {} frames from samples {start}..={end}, expected {} (a stream \
                 the decoder cannot handle? {REENCODE_HINT})",
                self.path.display(),
                out.len(),
                ranks.len()
            )));
        }
        // Ranks first..=last are all decoded and ascending, so they are one run of `out`: moved
        // out, not copied.
        let j = ranks.binary_search(&first).expect("rank decoded");
        Ok(out.drain(j..j + (last - first + 1)).collect())
    }
}

type Reader = ::mp4::Mp4Reader<std::io::BufReader<std::fs::File>>;

fn read_sample(reader: &mut Reader, track: u32, path: &Path, s: u32) -> Result<::mp4::Mp4Sample> {
    reader
        .read_sample(track, s)
        .map_err(|e| mp4_err(path, e))?
        .ok_or_else(|| Error::msg(format!("{}: sample {s} missing", path.display())))
}

/// An openh264 decoder that never flushes between packets. The crate's default flushes the
/// reorder buffer whenever a packet yields no picture, which on libx264 streams with a reorder
/// delay (LeRobot's `vcodec="h264"`: `has_b_frames=1`, g=2) leaks picture buffers until the
/// fourth GOP fails with `dsOutOfMemory` (16384, "PrefetchPic ERROR"); the remaining pictures are
/// taken by `flush_remaining` at the end instead.
pub(crate) fn openh264_decoder() -> std::result::Result<openh264::decoder::Decoder, openh264::Error>
{
    use openh264::decoder::{Decoder, DecoderConfig, Flush};
    Decoder::with_api_config(
        openh264::OpenH264API::from_source(),
        DecoderConfig::new().flush_after_decode(Flush::NoFlush),
    )
}

/// Samples `start..=end` (a run of closed GOPs) through openh264, in output order.
fn decode_h264(
    reader: &mut Reader,
    track: u32,
    path: &Path,
    head: &[u8],
    start: u32,
    end: u32,
) -> Result<Vec<RgbImage>> {
    let mut dec = openh264_decoder().map_err(|e| h264_err(path, e))?;
    let mut out: Vec<RgbImage> = Vec::new();
    let push = |out: &mut Vec<RgbImage>, yuv: &openh264::decoder::DecodedYUV<'_>| {
        use openh264::formats::YUVSource;
        out.push(yuv420_to_rgb(
            yuv.y(),
            yuv.u(),
            yuv.v(),
            yuv.dimensions(),
            yuv.strides(),
        ));
    };
    for s in start..=end {
        let sample = read_sample(reader, track, path, s)?;
        let mut packet = if s == start {
            head.to_vec()
        } else {
            Vec::new()
        };
        avcc_to_annex_b(&sample.bytes, &mut packet, path, s)?;
        if let Some(yuv) = dec.decode(&packet).map_err(|e| h264_err(path, e))? {
            push(&mut out, &yuv);
        }
    }
    for yuv in dec.flush_remaining().map_err(|e| h264_err(path, e))? {
        push(&mut out, &yuv);
    }
    Ok(out)
}

/// Samples `start..=end` (each an AV1 temporal unit) through rav1d, in output order.
#[cfg(feature = "av1")]
fn decode_av1(
    reader: &mut Reader,
    track: u32,
    path: &Path,
    config_obus: &[u8],
    start: u32,
    end: u32,
) -> Result<Vec<RgbImage>> {
    let ctx = |e: Error| Error::msg(format!("{}: {e}", path.display()));
    let mut dec = super::av1::Av1Decoder::new().map_err(ctx)?;
    let mut out = Vec::new();
    dec.send(config_obus, &mut out).map_err(ctx)?;
    for s in start..=end {
        let sample = read_sample(reader, track, path, s)?;
        dec.send(&sample.bytes, &mut out)
            .map_err(|e| Error::msg(format!("{}: sample {s}: {e}", path.display())))?;
    }
    dec.flush(&mut out).map_err(ctx)?;
    Ok(out)
}

/// The config OBUs of an `av1C` box payload (AV1-ISOBMFF §2.3.3: marker/version(1)
/// profile/level(1) tier/bit-depth/chroma flags(1) presentation delay(1), then OBUs).
fn av1c_config_obus<'a>(av1c: &'a [u8], path: &Path) -> Result<&'a [u8]> {
    const AV1C_FIELDS: usize = 4;
    const MARKER_VERSION_1: u8 = 0x81;
    match av1c.first() {
        Some(&MARKER_VERSION_1) if av1c.len() >= AV1C_FIELDS => Ok(&av1c[AV1C_FIELDS..]),
        _ => Err(Error::msg(format!(
            "{}: av1C box {:02x?}: expected marker/version byte 0x81 and at least 4 bytes",
            path.display(),
            &av1c[..av1c.len().min(AV1C_FIELDS)]
        ))),
    }
}

/// Frames `first..=last` (presentation ranks) of the video track of `path`.
pub fn decode_frames(path: &Path, first: usize, last: usize) -> Result<Vec<RgbImage>> {
    VideoTrack::open(path)?.frames(first, last)
}

/// Decodes every frame of the video track (H.264, or AV1 with the `av1` feature) of an MP4 file
/// to RGB, in presentation order.
pub fn read_mp4_frames(path: &Path) -> Result<Vec<RgbImage>> {
    let mut t = VideoTrack::open(path)?;
    if t.is_empty() {
        return Err(Error::msg(format!(
            "{}: the video track has no frames",
            path.display()
        )));
    }
    t.frames(0, t.len() - 1)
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
        // In presentation order: each decoded frame is closest to the source frame of its rank.
        let se = |a: &RgbImage, b: &RgbImage| -> f64 {
            a.as_raw()
                .iter()
                .zip(b.as_raw())
                .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
                .sum()
        };
        for (k, a) in all.iter().enumerate() {
            let best = (0..frames.len())
                .min_by(|&i, &j| se(a, &frames[i]).total_cmp(&se(a, &frames[j])))
                .unwrap();
            assert_eq!(best, k, "decoded frame {k} looks like source frame {best}");
        }
        for (a, b) in [(0, 0), (3, 7), (15, 19), (17, 17)] {
            let got = t.frames(a, b).unwrap();
            assert_eq!(got.len(), b - a + 1);
            for (k, g) in got.iter().enumerate() {
                assert_eq!(g, &all[a + k], "frame {}", a + k);
            }
        }
        assert!(t.frames(5, 20).is_err());
    }

    #[test]
    fn noisy_frames_round_trip_without_skipped_pictures() {
        // Noise is what an untrained model imagines; the encoder's rate control used to skip
        // one of these frames and write an empty sample.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("noise.mp4");
        let mut rng = crate::util::rng::SplitMix64::new(7);
        let frames: Vec<RgbImage> = (0..9)
            .map(|_| {
                RgbImage::from_fn(64, 64, |_, _| {
                    let v = rng.next_u64();
                    image::Rgb([v as u8, (v >> 8) as u8, (v >> 16) as u8])
                })
            })
            .collect();
        crate::video::write_mp4(&p, &frames, 8.0).unwrap();
        let back = read_mp4_frames(&p).unwrap();
        assert_eq!(back.len(), 9);
    }

    fn bmff(cc: &[u8; 4], payload: &[u8]) -> Vec<u8> {
        let mut b = ((BOX_HEADER + payload.len()) as u32).to_be_bytes().to_vec();
        b.extend_from_slice(cc);
        b.extend_from_slice(payload);
        b
    }

    /// A moov with one video trak whose stsd holds a `cc` entry (with an av1C child).
    fn fake_mp4(cc: &[u8; 4], av1c: &[u8]) -> Vec<u8> {
        let mut entry = vec![0u8; VISUAL_SAMPLE_ENTRY_FIELDS];
        entry[VISUAL_WIDTH_AT..VISUAL_WIDTH_AT + 4].copy_from_slice(&[0, 80, 0, 64]);
        entry.extend(bmff(b"av1C", av1c));
        let mut stsd = vec![0, 0, 0, 0, 0, 0, 0, 1];
        stsd.extend(bmff(cc, &entry));
        let mut hdlr = vec![0u8; HDLR_TYPE_AT];
        hdlr.extend_from_slice(b"vide");
        hdlr.extend_from_slice(&[0; 12]);
        let minf = bmff(b"minf", &bmff(b"stbl", &bmff(b"stsd", &stsd)));
        let mdia = bmff(b"mdia", &[bmff(b"hdlr", &hdlr), minf].concat());
        let mut f = bmff(b"ftyp", b"isom\0\0\0\0");
        f.extend(bmff(b"mdat", &[7; 33]));
        f.extend(bmff(b"moov", &bmff(b"trak", &mdia)));
        f
    }

    #[test]
    fn sample_entries_are_read_from_the_raw_moov() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mp4");
        std::fs::write(&p, fake_mp4(b"av01", &[0x81, 0, 0x0c, 0, 0x0a, 1, 0])).unwrap();
        let e = video_sample_entry(&p).unwrap();
        assert_eq!((e.width, e.height), (80, 64));
        assert_eq!(
            av1c_config_obus(e.av1c.as_ref().unwrap(), &p).unwrap(),
            &[0x0a, 1, 0]
        );
        assert!(av1c_config_obus(&[0x01, 0, 0, 0], &p).is_err());
        assert_eq!(sniff_codec(&p).unwrap(), VideoCodec::Av1);
        // No mvhd/tkhd: the demuxer's error, or without the `av1` feature the rebuild hint.
        let err = VideoTrack::open(&p).err().unwrap().to_string();
        if AV1_SUPPORTED {
            assert!(err.contains("a.mp4") && err.contains("mp4"), "{err}");
        } else {
            assert!(
                err.contains("AV1") && err.contains("--features av1"),
                "{err}"
            );
        }
        let h = dir.path().join("h.mp4");
        std::fs::write(&h, fake_mp4(b"hvc1", &[])).unwrap();
        assert_eq!(sniff_codec(&h).unwrap(), VideoCodec::Other("hvc1".into()));
        let err = VideoTrack::open(&h).err().unwrap().to_string();
        assert!(err.contains("`hvc1`") && err.contains("libx264"), "{err}");
        // Truncated: the box sizes run past the end of the file.
        let bytes = fake_mp4(b"av01", &[0x81, 0, 0, 0]);
        let t = dir.path().join("t.mp4");
        std::fs::write(&t, &bytes[..bytes.len() - 5]).unwrap();
        let err = sniff_codec(&t).err().unwrap().to_string();
        assert!(err.contains("t.mp4") && err.contains("size"), "{err}");
        std::fs::write(&t, b"not a video").unwrap();
        assert!(sniff_codec(&t).is_err());
    }
}
