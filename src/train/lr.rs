//! Learning-rate schedule: linear warmup, then constant or cosine decay to a floor
//! (`transformers.get_cosine_schedule_with_warmup` with a `min_lr_ratio` floor).

use super::config::{ScheduleKind, ScheduleSection};

/// The learning rate of optimiser step `step` (0-based: the first update uses `lr_at(0)`).
pub fn lr_at(base: f64, s: &ScheduleSection, step: usize, max_steps: usize) -> f64 {
    if step < s.warmup_steps {
        return base * (step + 1) as f64 / s.warmup_steps as f64;
    }
    match s.kind {
        ScheduleKind::Constant => base,
        ScheduleKind::Cosine => {
            let span = max_steps.saturating_sub(s.warmup_steps).max(1);
            let p = ((step - s.warmup_steps) as f64 / span as f64).min(1.0);
            let c = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
            base * (s.min_lr_ratio + (1.0 - s.min_lr_ratio) * c)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine() {
        let s = ScheduleSection {
            kind: ScheduleKind::Cosine,
            warmup_steps: 10,
            min_lr_ratio: 0.1,
        };
        assert!((lr_at(1.0, &s, 0, 110) - 0.1).abs() < 1e-12);
        assert!((lr_at(1.0, &s, 9, 110) - 1.0).abs() < 1e-12);
        assert!((lr_at(1.0, &s, 10, 110) - 1.0).abs() < 1e-12);
        // Half-way through the decay: floor + (1 - floor)/2.
        assert!((lr_at(1.0, &s, 60, 110) - 0.55).abs() < 1e-12);
        assert!((lr_at(1.0, &s, 110, 110) - 0.1).abs() < 1e-12);
        let c = ScheduleSection {
            kind: ScheduleKind::Constant,
            warmup_steps: 0,
            min_lr_ratio: 0.0,
        };
        assert_eq!(lr_at(2.0, &c, 5, 10), 2.0);
    }
}
