//! A one-line progress bar with ETA on stderr, drawn only when stderr is a terminal (hand-written:
//! one carriage-return line needs no crate).

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

pub struct Progress {
    label: &'static str,
    total: usize,
    done: AtomicUsize,
    start: Instant,
    enabled: bool,
    last: Mutex<Option<Instant>>,
}

fn fmt_duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}:{:02}:{:02}", s / 3600, (s / 60) % 60, s % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

impl Progress {
    pub fn new(label: &'static str, total: usize) -> Progress {
        let enabled = total > 0 && std::io::stderr().is_terminal();
        let p = Progress {
            label,
            total,
            done: AtomicUsize::new(0),
            start: Instant::now(),
            enabled,
            last: Mutex::new(None),
        };
        p.draw(0, true);
        p
    }

    /// Counts one finished item.
    pub fn inc(&self) {
        let d = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        self.draw(d, d == self.total);
    }

    fn draw(&self, done: usize, force: bool) {
        if !self.enabled {
            return;
        }
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        if !force && last.is_some_and(|t| now - t < Duration::from_millis(100)) {
            return;
        }
        *last = Some(now);
        let el = self.start.elapsed().as_secs_f64();
        let width = 30;
        let filled = (done * width).checked_div(self.total).unwrap_or(0);
        let eta = if done > 0 && done < self.total {
            format!("ETA {}", fmt_duration(el / done as f64 * (self.total - done) as f64))
        } else {
            format!("elapsed {}", fmt_duration(el))
        };
        let mut err = std::io::stderr().lock();
        let _ = write!(
            err,
            "\r{} [{}{}] {done}/{} {eta}   ",
            self.label,
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.total
        );
        let _ = err.flush();
    }

    /// Ends the line.
    pub fn finish(&self) {
        if self.enabled {
            self.draw(self.done.load(Ordering::Relaxed), true);
            eprintln!();
        }
    }
}
