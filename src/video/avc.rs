//! H.264 bitstream framing between the encoder/decoder's Annex-B form (start codes) and MP4's
//! AVCC form (length-prefixed NAL units, SPS/PPS in the `avcC` box), ISO/IEC 14496-15 §5.

use crate::{Error, Result};
use std::path::Path;

/// Splits an Annex-B stream into NAL units (without start codes).
pub(crate) fn split_annex_b(data: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 <= data.len() {
        if data[i] == 0 && data[i + 1] == 0 && data[i + 2] == 1 {
            starts.push(i + 3);
            i += 3;
        } else {
            i += 1;
        }
    }
    let mut out = Vec::with_capacity(starts.len());
    for (k, &s) in starts.iter().enumerate() {
        let mut e = if k + 1 < starts.len() {
            starts[k + 1] - 3
        } else {
            data.len()
        };
        // A 4-byte start code leaves one extra zero before the next 00 00 01.
        while e > s && data[e - 1] == 0 && k + 1 < starts.len() {
            e -= 1;
        }
        if e > s {
            out.push(&data[s..e]);
        }
    }
    out
}

const START_CODE: [u8; 4] = [0, 0, 0, 1];

/// The track's SPS and PPS as Annex-B NAL units (what a decoder must see before the first
/// sample it decodes).
pub(crate) fn parameter_sets_annex_b(t: &::mp4::Mp4Track, path: &Path) -> Result<Vec<u8>> {
    let sps = t.sequence_parameter_set().map_err(|e| mp4_err(path, e))?;
    let pps = t.picture_parameter_set().map_err(|e| mp4_err(path, e))?;
    let mut head = Vec::with_capacity(sps.len() + pps.len() + 2 * START_CODE.len());
    for p in [sps, pps] {
        head.extend_from_slice(&START_CODE);
        head.extend_from_slice(p);
    }
    Ok(head)
}

/// Appends the length-prefixed (AVCC) NAL units of MP4 sample `id` to `packet` in Annex-B form.
pub(crate) fn avcc_to_annex_b(
    mut b: &[u8],
    packet: &mut Vec<u8>,
    path: &Path,
    id: u32,
) -> Result<()> {
    while b.len() >= 4 {
        let len = u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as usize;
        if len > b.len() - 4 {
            return Err(Error::msg(format!(
                "{}: sample {id} has a NAL unit past its end",
                path.display()
            )));
        }
        packet.extend_from_slice(&START_CODE);
        packet.extend_from_slice(&b[4..4 + len]);
        b = &b[4 + len..];
    }
    Ok(())
}

fn mp4_err(path: &Path, e: ::mp4::Error) -> Error {
    Error::msg(format!("{}: MP4: {e}", path.display()))
}
