//! Tables that depend only on the latent grid (RoPE, the 2B sin-cos positional embedding, the
//! causal attention mask): built the first time a grid is seen and reused by every later call.

use crate::Result;
use std::sync::{Arc, Mutex};

/// A latent grid in patches: (frames, height, width) (token counts for the mask).
pub type Grid = (usize, usize, usize);

/// Grids kept at once (a run uses one or two; the oldest is dropped beyond this).
const MAX_GRIDS: usize = 8;

/// The tables built so far, oldest first.
type Built<T> = Vec<(Grid, Arc<T>)>;

/// Per-grid cache shared by the clones of one model.
#[derive(Debug)]
pub struct PerGrid<T> {
    built: Arc<Mutex<Built<T>>>,
}

impl<T> Clone for PerGrid<T> {
    fn clone(&self) -> Self {
        Self {
            built: self.built.clone(),
        }
    }
}

impl<T> Default for PerGrid<T> {
    fn default() -> Self {
        Self {
            built: Arc::new(Mutex::new(Vec::new())),
        }
    }
}

impl<T> PerGrid<T> {
    /// The table of `grid`, built by `build` the first time only.
    pub fn get_or_build(&self, grid: Grid, build: impl FnOnce() -> Result<T>) -> Result<Arc<T>> {
        // A panic elsewhere cannot leave a half-written entry (entries are pushed whole).
        let mut built = self.built.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, t)) = built.iter().find(|(g, _)| *g == grid) {
            return Ok(t.clone());
        }
        let t = Arc::new(build()?);
        if built.len() >= MAX_GRIDS {
            built.remove(0);
        }
        built.push((grid, t.clone()));
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builds_once_per_grid_and_bounds_the_count() {
        let c = PerGrid::<usize>::default();
        let mut calls = 0;
        for _ in 0..3 {
            let v = c
                .get_or_build((1, 2, 3), || {
                    calls += 1;
                    Ok(6)
                })
                .unwrap();
            assert_eq!(*v, 6);
        }
        assert_eq!(calls, 1);
        // A clone shares the tables.
        let shared = c.clone();
        shared
            .get_or_build((1, 2, 3), || panic!("rebuilt"))
            .unwrap();
        for f in 0..2 * MAX_GRIDS {
            c.get_or_build((f, 9, 9), || Ok(f)).unwrap();
        }
        assert_eq!(c.built.lock().unwrap().len(), MAX_GRIDS);
    }
}
