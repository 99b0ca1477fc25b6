//! Phase timers for profiling (feature `profile`): `prof::span("name")` returns a guard that adds
//! the elapsed time to a global table on drop; `prof::report()` prints and clears it. Without the
//! feature every call compiles to nothing; `cpu_seconds` is always there (the profile example uses it).

#[cfg(feature = "profile")]
mod imp {
    use std::sync::Mutex;
    use std::time::{Duration, Instant};

    use super::cpu_seconds;

    type Entry = (&'static str, Duration, f64, u64);
    static TABLE: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

    #[derive(Debug)]
    pub struct Span(&'static str, Instant, f64);

    impl Drop for Span {
        fn drop(&mut self) {
            let dt = self.1.elapsed();
            let cpu = cpu_seconds() - self.2;
            if let Ok(mut t) = TABLE.lock() {
                match t.iter_mut().find(|e| e.0 == self.0) {
                    Some(e) => {
                        e.1 += dt;
                        e.2 += cpu;
                        e.3 += 1;
                    }
                    None => t.push((self.0, dt, cpu, 1)),
                }
            }
        }
    }

    pub fn span(name: &'static str) -> Span {
        Span(name, Instant::now(), cpu_seconds())
    }

    /// The table as text (name, seconds, calls), cleared.
    pub fn report() -> String {
        let mut out = String::new();
        if let Ok(mut t) = TABLE.lock() {
            for (name, dt, cpu, calls) in t.drain(..) {
                let wall = dt.as_secs_f64();
                out.push_str(&format!(
                    "{name:<28} wall {wall:>9.3} s  cpu {cpu:>9.2} s {calls:>8} calls\n"
                ));
            }
        }
        out
    }
}

#[cfg(not(feature = "profile"))]
mod imp {
    #[derive(Debug)]
    pub struct Span;

    // Empty, so that `drop(span)` ends a phase the same way with and without the feature.
    impl Drop for Span {
        fn drop(&mut self) {}
    }

    #[inline(always)]
    pub fn span(_name: &'static str) -> Span {
        Span
    }

    pub fn report() -> String {
        String::new()
    }
}

pub use imp::{Span, report, span};

/// CPU seconds of the whole process (all threads), from /proc/self/stat (10 ms ticks; 0 where
/// that file does not exist).
pub fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (tick(11) + tick(12)) / 100.0
}
