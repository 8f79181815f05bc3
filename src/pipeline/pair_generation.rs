//! Which images of a collection to match with which: the exhaustive and sequential pairings of
//! hloc's `pairs_from_exhaustive` and `pairs_from_sequential`, written as a pairs file that
//! [`parse_pairs`](crate::pipeline::pairs::parse_pairs) (and so `openglue match-pairs`) reads.
//!
//! Images are numbered `0..n` in the order given (a sorted directory listing, or a list file's
//! order). A pair is written `(i, j)`: image `i` is the pairs file's `path_A`, `j` its `path_B`.
//!
//! - [`Pairing::Exhaustive`]: every unordered pair once, `(i, j)` for `i < j`, by `i` then `j`;
//!   `n(n−1)/2` pairs (hloc `pairs_from_exhaustive` with one list).
//! - [`Pairing::Sequential`] without `wrap`: each image with the next `window` images, `(i, i + k)`
//!   for `1 ≤ k ≤ window`, `i + k < n`, by `i` then `k` (hloc `pairs_from_sequential` with its
//!   `quadratic_overlap` off and no loop closure; `window` is its `window_size` / `--overlap`).
//! - [`Pairing::Sequential`] with `wrap`: the images as a ring, for a sequence that ends where it
//!   began: `(i, (i + k) mod n)` for `1 ≤ k ≤ window`, by `i` then `k`, each unordered pair once
//!   (a pair that both steps `k` and `n − k` reach is written from the shorter step, and for
//!   `k = n/2` from the image whose step does not wrap). The last images are thus paired with the first ones, the
//!   later image as `path_A`. hloc has no such option: its `use_loop_closure` adds pairs found by
//!   image retrieval, which this module does not do, nor its `quadratic_overlap` pairs `(i, i + 2^k)`.
//!
//! A pairs file splits lines at white space and skips lines starting with `#`, so an image name
//! must be non-empty, hold no white space (Unicode `White_Space`, as
//! [`str::split_whitespace`]), not start with `#` and not start with a byte-order mark (which the
//! parser drops at the start of the file): [`check_image_name`]. A name listed twice would give
//! pairs of an image with itself and repeated pairs: [`find_duplicate`].

use std::collections::HashMap;

use crate::core::error::{Error, Result};
use crate::core::text::{clip, BYTE_ORDER_MARK};

/// How the images of a collection are paired (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pairing {
    /// Every unordered pair once.
    Exhaustive,
    /// Each image with the next `window` images, around the end when `wrap` is set.
    Sequential {
        /// How many following images each image is paired with, ≥ 1.
        window: usize,
        /// Whether the sequence is a ring (the last images paired with the first ones).
        wrap: bool,
    },
}

impl Pairing {
    /// [`Pairing::Sequential`], refusing `window = 0` (which pairs nothing).
    pub fn sequential(window: usize, wrap: bool) -> Result<Self> {
        if window == 0 {
            return Err(Error::Config(
                "a sequential pairing needs a window of at least 1 (each image with the next `window` images)".into(),
            ));
        }
        Ok(Pairing::Sequential { window, wrap })
    }

    /// The largest step `k` used among `n` images and whether steps wrap around the end.
    /// Exhaustive is the sequential pairing whose window reaches every later image. On a ring a
    /// step beyond `n/2` is the shorter step back from the other image, which that one takes.
    fn steps(&self, n: usize) -> (usize, bool) {
        match *self {
            Pairing::Exhaustive => (n.saturating_sub(1), false),
            Pairing::Sequential { window, wrap: false } => (window.min(n.saturating_sub(1)), false),
            Pairing::Sequential { window, wrap: true } => (window.min(n / 2), true),
        }
    }

    /// The pairs `(i, j)` of `n` images, in the order described in the module docs; each
    /// unordered pair at most once, never `i = j`. Lazy: `n(n−1)/2` pairs need no memory.
    pub fn pairs(&self, n: usize) -> PairIter {
        let (max_step, wrap) = self.steps(n);
        PairIter { n, max_step, wrap, i: 0, k: 1 }
    }

    /// How many pairs [`Pairing::pairs`] yields for `n` images (saturating at `u64::MAX`).
    pub fn count(&self, n: usize) -> u64 {
        let (m, wrap) = self.steps(n);
        let (n, m) = (n as u128, m as u128);
        let count = if wrap {
            // Each image has min(2m, n − 1) ring neighbours within m steps.
            n * (2 * m).min(n.saturating_sub(1)) / 2
        } else {
            // Step k pairs the n − k images that have a k-th successor.
            m * n - m * (m + 1) / 2
        };
        u64::try_from(count).unwrap_or(u64::MAX)
    }

    /// In how many pairs image `i` (of `n`) appears, as `path_A` or `path_B`.
    pub fn partners(&self, n: usize, i: usize) -> usize {
        let (m, wrap) = self.steps(n);
        if i >= n {
            0
        } else if wrap {
            m.saturating_mul(2).min(n - 1)
        } else {
            m.min(i) + m.min(n - 1 - i)
        }
    }
}

/// The pairs of [`Pairing::pairs`], as index pairs `(i, j)` into the image list.
#[derive(Clone, Debug)]
pub struct PairIter {
    n: usize,
    max_step: usize,
    wrap: bool,
    i: usize,
    k: usize,
}

impl Iterator for PairIter {
    type Item = (usize, usize);

    fn next(&mut self) -> Option<(usize, usize)> {
        while self.i < self.n {
            let (i, k) = (self.i, self.k);
            if k > self.max_step {
                self.i += 1;
                self.k = 1;
                continue;
            }
            self.k += 1;
            let j = i + k;
            if j < self.n {
                return Some((i, j));
            }
            if !self.wrap {
                // Every larger step also runs past the end.
                self.k = self.max_step + 1;
                continue;
            }
            // Around the ring, the pair is also reached from j − n with step n − k ≥ k: for
            // k = n/2 that step does not wrap, and the pair was written from there.
            if k < self.n - k {
                return Some((i, j - self.n));
            }
        }
        None
    }
}

/// Why `name` cannot be written in a pairs file, or `Ok` (see the module docs).
pub fn check_image_name(name: &str) -> std::result::Result<(), String> {
    if name.is_empty() {
        return Err("the name is empty".into());
    }
    if let Some(c) = name.chars().find(|c| c.is_whitespace()) {
        return Err(format!(
            "\"{}\" contains white space ({:?}), which a pairs file cannot hold: its lines are split at white space",
            clip(name),
            c
        ));
    }
    if name.starts_with('#') {
        return Err(format!("\"{}\" starts with '#', which marks a comment line in a pairs file", clip(name)));
    }
    if name.starts_with(BYTE_ORDER_MARK) {
        return Err(format!("\"{}\" starts with a byte-order mark, which a pairs file drops", clip(name)));
    }
    Ok(())
}

/// The positions `(first, second)` of the first name that occurs twice, by its second occurrence.
pub fn find_duplicate<S: AsRef<str>>(names: &[S]) -> Option<(usize, usize)> {
    let mut seen = HashMap::with_capacity(names.len());
    for (i, name) in names.iter().enumerate() {
        if let Some(&first) = seen.get(name.as_ref()) {
            return Some((first, i));
        }
        seen.insert(name.as_ref(), i);
    }
    None
}

/// The pairs file of `names` under `pairing`: one `path_A path_B` line per pair, each ending in
/// `\n`, in the order of [`Pairing::pairs`]. Every name is checked ([`check_image_name`],
/// [`find_duplicate`]); an error gives its position (0-based) in `names`.
///
/// ```
/// use openglue::pipeline::pair_generation::{pairs_text, Pairing};
/// use openglue::pipeline::pairs::parse_pairs;
///
/// let names = ["a.png", "b.png", "c.png", "d.png"];
/// let ring = pairs_text(&names, Pairing::sequential(1, true)?)?;
/// assert_eq!(ring, "a.png b.png\nb.png c.png\nc.png d.png\nd.png a.png\n");
/// let all = pairs_text(&names, Pairing::Exhaustive)?;
/// assert_eq!(parse_pairs(&all, "pairs.txt")?.len(), 4 * 3 / 2);
/// # Ok::<(), openglue::Error>(())
/// ```
pub fn pairs_text<S: AsRef<str>>(names: &[S], pairing: Pairing) -> Result<String> {
    for (i, name) in names.iter().enumerate() {
        check_image_name(name.as_ref()).map_err(|why| Error::invalid("image name", format!("name {i}: {why}")))?;
    }
    if let Some((first, second)) = find_duplicate(names) {
        return Err(Error::invalid(
            "image names",
            format!("names {first} and {second} are both \"{}\"", clip(names[first].as_ref())),
        ));
    }
    let mut text = String::new();
    for (i, j) in pairing.pairs(names.len()) {
        text.push_str(names[i].as_ref());
        text.push(' ');
        text.push_str(names[j].as_ref());
        text.push('\n');
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// The definition, pair by pair: ring distance (or forward distance) within the window.
    fn by_definition(n: usize, window: usize, wrap: bool) -> BTreeSet<(usize, usize)> {
        let mut set = BTreeSet::new();
        for i in 0..n {
            for j in i + 1..n {
                let d = if wrap { (j - i).min(n - (j - i)) } else { j - i };
                if d <= window {
                    set.insert((i, j));
                }
            }
        }
        set
    }

    #[test]
    fn every_pairing_yields_its_definition_once_with_the_counted_number_and_partners() {
        for n in 0..12 {
            for window in 1..14 {
                for wrap in [false, true] {
                    let p = Pairing::sequential(window, wrap).unwrap();
                    let pairs: Vec<_> = p.pairs(n).collect();
                    let unordered: BTreeSet<_> = pairs.iter().map(|&(i, j)| (i.min(j), i.max(j))).collect();
                    assert_eq!(unordered.len(), pairs.len(), "n={n} window={window} wrap={wrap}: repeated pair");
                    assert_eq!(unordered, by_definition(n, window, wrap), "n={n} window={window} wrap={wrap}");
                    assert_eq!(p.count(n), pairs.len() as u64, "n={n} window={window} wrap={wrap}");
                    for i in 0..n {
                        let seen = pairs.iter().filter(|&&(a, b)| a == i || b == i).count();
                        assert_eq!(p.partners(n, i), seen, "n={n} window={window} wrap={wrap} i={i}");
                    }
                }
            }
            let all: Vec<_> = Pairing::Exhaustive.pairs(n).collect();
            let expected: Vec<_> = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
            assert_eq!(all, expected);
            assert_eq!(Pairing::Exhaustive.count(n), (n * n.saturating_sub(1) / 2) as u64);
        }
    }

    #[test]
    fn a_huge_collection_is_counted_without_overflow() {
        let n = 1_000_000_000usize;
        assert_eq!(Pairing::Exhaustive.count(n), 499_999_999_500_000_000);
        assert_eq!(Pairing::sequential(10, true).unwrap().count(n), 10 * n as u64);
        assert_eq!(Pairing::sequential(usize::MAX, true).unwrap().partners(n, 3), n - 1);
    }

    #[test]
    fn bad_names_and_a_zero_window_are_refused() {
        assert!(Pairing::sequential(0, false).is_err());
        for bad in ["", "a b.png", "a\nb.png", "a\u{3000}b.png", "#a.png", "\u{feff}a.png"] {
            assert!(check_image_name(bad).is_err(), "{bad:?}");
        }
        assert!(check_image_name("dir/a#1.png").is_ok());
        let e = pairs_text(&["a.png", "b.png", "a.png"], Pairing::Exhaustive).unwrap_err().to_string();
        assert!(e.contains("names 0 and 2"), "{e}");
    }
}
