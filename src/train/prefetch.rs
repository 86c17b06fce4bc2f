//! The trainer's micro-batches built ahead of the step on a background thread (`data.prefetch`
//! of them at most), so window drawing, decoding, text embedding and VAE encoding overlap the
//! DiT's forward and backward.
//!
//! Batch c of the stream is a pure function of its stream position (the samples it holds are
//! seeded by position, and the encoder's moments do not depend on the memo), so building it
//! early changes no value: a run with prefetch equals one without, bit for bit, and resume
//! restarts the stream at the saved position.

use super::batch::Batch;
use crate::{Error, Result};
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::Scope;

/// A micro-batch's position: the stream's sample count before it.
pub type Cursor = u64;

/// Where the trainer takes its micro-batches from, in stream order.
pub struct Feed<'a> {
    kind: Kind<'a>,
    /// The position last taken.
    last: Option<Cursor>,
}

type Produce<'a> = Box<dyn FnMut(Cursor) -> Result<Batch> + Send + 'a>;

enum Kind<'a> {
    /// Built when asked (prefetch 0).
    Inline(Produce<'a>),
    /// Built by a background thread at positions `first, first + stride, ...`.
    Ahead {
        rx: Receiver<(Cursor, Result<Batch>)>,
    },
}

impl<'a> Feed<'a> {
    /// Starts the feed at `first`: with `depth` > 0, a thread of `scope` builds the batches at
    /// `first + k·stride` in order, at most `depth` of them waiting; with 0 the batch is built
    /// when [`Self::take`] asks for it. The thread stops when the feed is dropped (or after an
    /// error, which `take` returns).
    pub fn start<'scope, 'env>(
        scope: &'scope Scope<'scope, 'env>,
        depth: usize,
        first: Cursor,
        stride: u64,
        mut produce: impl FnMut(Cursor) -> Result<Batch> + Send + 'scope,
    ) -> Feed<'scope> {
        if depth == 0 {
            return Feed {
                kind: Kind::Inline(Box::new(produce)),
                last: None,
            };
        }
        let (tx, rx) = sync_channel(depth - 1);
        std::thread::Builder::new()
            .name("videovla-prefetch".into())
            .spawn_scoped(scope, move || {
                let mut at = first;
                loop {
                    let b = produce(at);
                    let failed = b.is_err();
                    // A send fails once the feed is dropped: the run is over.
                    if tx.send((at, b)).is_err() || failed {
                        return;
                    }
                    at += stride;
                }
            })
            .expect("spawning the prefetch thread");
        Feed {
            kind: Kind::Ahead { rx },
            last: None,
        }
    }

    /// The batch at `at`. Batches before `at` that were built but not asked for (micro-batches
    /// of a step that stopped early) are dropped; `at` must not go backwards.
    pub fn take(&mut self, at: Cursor) -> Result<Batch> {
        if let Some(last) = self.last.filter(|&l| at <= l) {
            return Err(Error::msg(format!(
                "prefetch: asked for the batch at sample {at} after the one at {last}"
            )));
        }
        self.last = Some(at);
        match &mut self.kind {
            Kind::Inline(produce) => produce(at),
            Kind::Ahead { rx } => loop {
                let (c, b) = rx.recv().map_err(|_| {
                    Error::msg(format!(
                        "the prefetch thread stopped before building the batch at sample {at}"
                    ))
                })?;
                if c == at {
                    return b;
                }
                if c > at {
                    return Err(Error::msg(format!(
                        "prefetch: asked for the batch at sample {at}, off the stream (now at {c})"
                    )));
                }
                // An error of a batch never asked for is not this step's: it surfaces again
                // (the thread stops after it) as a closed stream.
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use std::sync::atomic::{AtomicU64, Ordering};

    fn batch_at(c: Cursor) -> Result<Batch> {
        let dev = Device::Cpu;
        Ok(Batch {
            frames: vec![None],
            moments: None,
            obs_moments: None,
            cached: false,
            actions: Tensor::new(&[c as f32], &dev)?,
            text: Tensor::zeros(1, candle_core::DType::F32, &dev)?,
            keys: vec![("d".into(), c as usize, 0)],
        })
    }

    fn cursor_of(b: &Batch) -> u64 {
        b.keys[0].1 as u64
    }

    #[test]
    fn ahead_and_inline_give_the_same_stream_and_skip_what_is_not_asked() {
        for depth in [0, 1, 3] {
            std::thread::scope(|s| {
                let mut feed = Feed::start(s, depth, 8, 4, batch_at);
                let mut got = Vec::new();
                // 20 is skipped (a step that stopped early).
                for at in [8, 12, 16, 24, 28] {
                    got.push(cursor_of(&feed.take(at).unwrap()));
                }
                assert_eq!(got, [8, 12, 16, 24, 28], "depth {depth}");
                let err = feed.take(16).err().expect("going backwards is refused");
                assert!(
                    err.to_string().contains("at sample 16 after the one at 28"),
                    "{err}"
                );
            });
        }
    }

    #[test]
    fn builds_at_most_depth_ahead() {
        let built = AtomicU64::new(0);
        std::thread::scope(|s| {
            let mut feed = Feed::start(s, 2, 0, 1, |c| {
                built.fetch_add(1, Ordering::SeqCst);
                batch_at(c)
            });
            feed.take(0).unwrap();
            // One taken, one waiting in the channel, one built and blocked on the send: wait
            // until the thread got that far (however loaded the machine), then check it stays.
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
            while built.load(Ordering::SeqCst) < 3 && std::time::Instant::now() < deadline {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
            assert_eq!(built.load(Ordering::SeqCst), 3);
        });
    }

    #[test]
    fn an_error_reaches_the_step_that_asked_and_stops_the_thread() {
        std::thread::scope(|s| {
            let mut feed = Feed::start(s, 2, 0, 1, |c| {
                if c == 2 {
                    Err(Error::msg("episode 7: bad frame"))
                } else {
                    batch_at(c)
                }
            });
            feed.take(0).unwrap();
            feed.take(1).unwrap();
            let e = feed.take(2).err().unwrap().to_string();
            assert!(e.contains("episode 7: bad frame"), "{e}");
            let e = feed.take(3).err().unwrap().to_string();
            assert!(e.contains("stopped before building"), "{e}");
        });
    }
}
