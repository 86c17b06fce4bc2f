//! AV1 decoding with `rav1d`, the Rust port of dav1d, through its dav1d-compatible API
//! (`dav1d_open` / `dav1d_send_data` / `dav1d_get_picture`, as FFmpeg's `libdav1d.c` drives it).
//!
//! The decoder runs two frame contexts on two threads. One would do (the data loader already
//! decodes on a worker pool), but with a single frame context rav1d 1.1 turns *any* decode error
//! into a process abort (its `on_error` unwraps a frame header `rav1d_decode_frame_exit` already
//! took, and the panic cannot unwind through the C ABI: memorysafety/rav1d#1497); with two, a
//! corrupt stream comes back as `EINVAL` (tests/video_decode.rs `corrupt_av1_is_an_error_not_an_abort`).
//! Pictures are 8-bit 4:2:0 (what LeRobot writes: `libsvtav1`, `yuv420p`) and are converted to
//! RGB8 with the same FFmpeg-compatible converter as H.264 ([`super::yuv`]). Film grain is
//! applied (dav1d's default, and FFmpeg's). Other layouts or bit depths are reported, not guessed.

use crate::{Error, Result};
use image::RgbImage;
use rav1d::include::dav1d::data::Dav1dData;
use rav1d::include::dav1d::dav1d::{Dav1dContext, Dav1dSettings};
use rav1d::include::dav1d::headers::DAV1D_PIXEL_LAYOUT_I420;
use rav1d::include::dav1d::picture::Dav1dPicture;
use rav1d::src::lib as dav1d;
use std::mem::MaybeUninit;
use std::ptr::NonNull;

/// dav1d's "call me again" result: send/receive the other way round first (`-EAGAIN`).
const DAV1D_EAGAIN: i32 = -libc::EAGAIN;
/// Threads and frame contexts per decoder: the fewest that avoid rav1d's single-context abort.
const DECODER_THREADS: i32 = 2;
const MAX_FRAME_DELAY: i32 = 2;
/// The only bit depth this build decodes (rav1d's `bitdepth_8` feature).
const BITS_PER_COMPONENT: i32 = 8;

fn dav1d_err(what: &str, code: i32) -> Error {
    let os = std::io::Error::from_raw_os_error(-code);
    Error::msg(format!("AV1 decode: {what} failed ({code}: {os})"))
}

/// An open AV1 decoder; closed on drop.
pub struct Av1Decoder {
    ctx: Option<Dav1dContext>,
}

impl Av1Decoder {
    pub fn new() -> Result<Self> {
        let mut s = MaybeUninit::<Dav1dSettings>::uninit();
        // SAFETY: `dav1d_default_settings` writes every field of the settings it is given.
        let mut s = unsafe {
            dav1d::dav1d_default_settings(NonNull::new_unchecked(s.as_mut_ptr()));
            s.assume_init()
        };
        s.n_threads = DECODER_THREADS;
        s.max_frame_delay = MAX_FRAME_DELAY;
        let mut ctx: Option<Dav1dContext> = None;
        // SAFETY: both pointers come from live locals; `ctx` is written on success.
        let r = unsafe {
            dav1d::dav1d_open(Some(NonNull::from(&mut ctx)), Some(NonNull::from(&mut s)))
        };
        if r.0 != 0 || ctx.is_none() {
            return Err(dav1d_err("dav1d_open", r.0));
        }
        Ok(Self { ctx })
    }

    /// Sends the OBUs of one temporal unit (an MP4 sample, or the `av1C` config OBUs) and
    /// appends every picture that becomes ready to `out`.
    pub fn send(&mut self, obus: &[u8], out: &mut Vec<RgbImage>) -> Result<()> {
        if obus.is_empty() {
            return Ok(());
        }
        let mut data = Dav1dData::default();
        // SAFETY: `dav1d_data_create` allocates `len` bytes owned by `data` (null on failure).
        let buf = unsafe { dav1d::dav1d_data_create(Some(NonNull::from(&mut data)), obus.len()) };
        if buf.is_null() {
            return Err(Error::msg(format!(
                "AV1 decode: could not allocate {} bytes of input",
                obus.len()
            )));
        }
        // SAFETY: `buf` points to `obus.len()` writable bytes that do not overlap `obus`.
        unsafe { std::ptr::copy_nonoverlapping(obus.as_ptr(), buf, obus.len()) };
        let res = loop {
            // SAFETY: `ctx` is open; `data` is a live `Dav1dData` that dav1d may consume.
            let r = unsafe { dav1d::dav1d_send_data(self.ctx, Some(NonNull::from(&mut data))) };
            match r.0 {
                0 if data.sz == 0 => break Ok(()),
                // Partly consumed, or the decoder is full: take pictures out, then go on.
                0 | DAV1D_EAGAIN => {
                    if !self.receive(out)? && r.0 == DAV1D_EAGAIN {
                        break Err(Error::msg(
                            "AV1 decode: the decoder refused input but had no picture to give",
                        ));
                    }
                }
                e => break Err(dav1d_err("dav1d_send_data", e)),
            }
        };
        if data.sz > 0 {
            // SAFETY: `data` still owns its buffer (not consumed); unref frees it.
            unsafe { dav1d::dav1d_data_unref(Some(NonNull::from(&mut data))) };
        }
        res?;
        self.receive(out)?;
        Ok(())
    }

    /// Drains the pictures still held at the end of the stream.
    pub fn flush(&mut self, out: &mut Vec<RgbImage>) -> Result<()> {
        while self.receive(out)? {}
        Ok(())
    }

    /// Appends every ready picture to `out`; whether there was at least one.
    fn receive(&mut self, out: &mut Vec<RgbImage>) -> Result<bool> {
        let mut any = false;
        loop {
            let mut pic = Dav1dPicture::default();
            // SAFETY: `ctx` is open; `pic` is a live picture dav1d writes on success.
            let r = unsafe { dav1d::dav1d_get_picture(self.ctx, Some(NonNull::from(&mut pic))) };
            match r.0 {
                0 => {
                    let rgb = picture_to_rgb(&pic);
                    // SAFETY: `pic` was filled by `dav1d_get_picture` and is released once.
                    unsafe { dav1d::dav1d_picture_unref(Some(NonNull::from(&mut pic))) };
                    out.push(rgb?);
                    any = true;
                }
                DAV1D_EAGAIN => return Ok(any),
                e => return Err(dav1d_err("dav1d_get_picture", e)),
            }
        }
    }
}

impl Drop for Av1Decoder {
    fn drop(&mut self) {
        if self.ctx.is_some() {
            // SAFETY: `ctx` came from `dav1d_open` and is closed once (dav1d sets it to None).
            unsafe { dav1d::dav1d_close(Some(NonNull::from(&mut self.ctx))) };
        }
    }
}

/// An 8-bit 4:2:0 picture to RGB8 (FFmpeg-compatible BT.601 converter).
fn picture_to_rgb(pic: &Dav1dPicture) -> Result<RgbImage> {
    let p = &pic.p;
    if p.bpc != BITS_PER_COMPONENT {
        return Err(Error::msg(format!(
            "AV1 decode: {}-bit video; this build decodes 8-bit AV1 only",
            p.bpc
        )));
    }
    if p.layout != DAV1D_PIXEL_LAYOUT_I420 {
        return Err(Error::msg(format!(
            "AV1 decode: chroma layout {} (0 = 4:0:0, 1 = 4:2:0, 2 = 4:2:2, 3 = 4:4:4); only 4:2:0 \
             (yuv420p, LeRobot's default) is converted",
            p.layout
        )));
    }
    let (w, h) = (p.w as usize, p.h as usize);
    let (sy, sc) = (pic.stride[0], pic.stride[1]);
    let (Some(y), Some(u), Some(v)) = (pic.data[0], pic.data[1], pic.data[2]) else {
        return Err(Error::msg("AV1 decode: picture without planes"));
    };
    if sy < w as isize || sc < w.div_ceil(2) as isize {
        return Err(Error::msg(format!(
            "AV1 decode: unexpected plane strides {sy}/{sc} for width {w}"
        )));
    }
    let (sy, sc) = (sy as usize, sc as usize);
    let ch = h.div_ceil(2);
    // SAFETY: dav1d's planes hold `stride · rows` bytes each (luma h rows, chroma ceil(h/2)),
    // alive until the picture is unreferenced, which happens after this function returns.
    let (y, u, v) = unsafe {
        (
            std::slice::from_raw_parts(y.as_ptr().cast::<u8>(), sy * h),
            std::slice::from_raw_parts(u.as_ptr().cast::<u8>(), sc * ch),
            std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), sc * ch),
        )
    };
    Ok(super::yuv::yuv420_to_rgb(y, u, v, (w, h), (sy, sc, sc)))
}
