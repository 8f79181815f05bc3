//! The inputs of `openglue estimate`: a correspondence CSV, and batch problems as JSON lines.
//!
//! **Correspondence CSV**: one correspondence `x0,y0,x1,y1` per line, pixels (x right, y down).
//! Blank lines and one header line (the first non-blank line, when none of its fields is a
//! number) are skipped; any other line that is not four finite numbers is an error naming its
//! line number (1-based) and quoting at most [`EXCERPT_CHARS`](crate::core::text::EXCERPT_CHARS) characters of it, escaped.
//!
//! **Batch JSON lines**: one problem per line,
//! `{"x0": [[x, y], …], "x1": [[x, y], …], "k0": [fx, fy, cx, cy], "k1": […], "seed": S}`;
//! `k0`, `k1` and `seed` are optional (essential estimation needs the intrinsics; the caller checks
//! that), unknown fields are ignored, blank lines are skipped. `x0` and `x1` have the same length;
//! intrinsics are finite with `fx, fy > 0`. Errors name the line.
//!
//! Both accept CRLF line ends and drop a leading UTF-8 byte-order mark.

use serde::Deserialize;

use crate::core::error::{Error, Result};
use crate::core::text::{excerpt, shorten, strip_bom};
use crate::geometry::linalg::Mat3;
use crate::geometry::solvers::Point;
use crate::pipeline::matching::intrinsics_from_values;

/// Parses a correspondence CSV (see the module docs) into the points of image 0 and image 1;
/// `source` names the file in errors.
pub fn parse_correspondences_csv(text: &str, source: &str) -> Result<(Vec<Point>, Vec<Point>)> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let mut seen_first = false;
    for (i, line) in strip_bom(text).lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let first = !seen_first;
        seen_first = true;
        let bad = |why: &str| Error::format(source, format!("line {}: {why}: {}", i + 1, excerpt(line)));
        if first && line.split(',').all(|f| f.trim().parse::<f64>().is_err()) {
            continue; // header
        }
        // Five fields are enough to tell a wrong count; a long line is not collected.
        let fields: Vec<&str> = line.splitn(6, ',').take(5).map(str::trim).collect();
        let nums: Vec<Option<f64>> = fields.iter().map(|f| f.parse::<f64>().ok()).collect();
        if fields.len() != 4 {
            let count = line.split(',').count();
            return Err(bad(&format!("expected 4 comma-separated values x0,y0,x1,y1, found {count}")));
        }
        let mut v = [0.0; 4];
        for (k, n) in nums.iter().enumerate() {
            match n {
                Some(x) if x.is_finite() => v[k] = *x,
                Some(_) => return Err(bad(&format!("value {} is not finite", k + 1))),
                None => return Err(bad(&format!("value {} is not a number", k + 1))),
            }
        }
        a.push([v[0], v[1]]);
        b.push([v[2], v[3]]);
    }
    Ok((a, b))
}

/// One problem of a batch file (see the module docs), checked.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchProblem {
    /// Points in image 0, pixels.
    pub x0: Vec<Point>,
    /// The corresponding points in image 1 (as many as `x0`).
    pub x1: Vec<Point>,
    /// `K` of image 0, from `k0`.
    pub k0: Option<Mat3>,
    /// `K` of image 1, from `k1`.
    pub k1: Option<Mat3>,
    /// The sampler's seed for this problem; `None` leaves the caller's default.
    pub seed: Option<u64>,
}

#[derive(Deserialize)]
struct RawProblem {
    x0: Vec<Point>,
    x1: Vec<Point>,
    k0: Option<[f64; 4]>,
    k1: Option<[f64; 4]>,
    seed: Option<u64>,
}

/// The non-blank lines of a batch file with their 1-based numbers (a leading byte-order mark
/// dropped), for [`parse_batch_line`].
pub fn batch_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    strip_bom(text).lines().enumerate().filter(|(_, l)| !l.trim().is_empty()).map(|(i, l)| (i + 1, l))
}

/// Parses line `line_no` (1-based) of a batch file; `source` names the file in errors.
pub fn parse_batch_line(line: &str, source: &str, line_no: usize) -> Result<BatchProblem> {
    let bad = |why: String| Error::format(source, format!("line {line_no}: {why}"));
    // serde_json quotes an offending string value whole; a 10 MB one is cut.
    let p: RawProblem = serde_json::from_str(line).map_err(|e| bad(shorten(&e.to_string(), 200)))?;
    if p.x0.len() != p.x1.len() {
        return Err(bad(format!("x0 has {} points but x1 has {}; expected as many", p.x0.len(), p.x1.len())));
    }
    let k = |v: Option<[f64; 4]>, name: &str| -> Result<Option<Mat3>> {
        v.map(|v| intrinsics_from_values(v, name).map_err(|e| bad(e.to_string()))).transpose()
    };
    Ok(BatchProblem { k0: k(p.k0, "k0")?, k1: k(p.k1, "k1")?, x0: p.x0, x1: p.x1, seed: p.seed })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn csv_err(text: &str) -> String {
        parse_correspondences_csv(text, "c.csv").unwrap_err().to_string()
    }

    #[test]
    fn csv_with_header_blank_lines_and_crlf() {
        let (a, b) = parse_correspondences_csv("x0,y0,x1,y1\r\n\r\n1,2,3,4\r\n 5 , 6,7,8.5\n", "c.csv").unwrap();
        assert_eq!(a, vec![[1.0, 2.0], [5.0, 6.0]]);
        assert_eq!(b, vec![[3.0, 4.0], [7.0, 8.5]]);
    }

    #[test]
    fn a_leading_bom_is_dropped_before_a_header_or_a_number() {
        let (a, _) = parse_correspondences_csv("\u{feff}1,2,3,4\n", "c.csv").unwrap();
        assert_eq!(a, vec![[1.0, 2.0]]);
        let (a, _) = parse_correspondences_csv("\u{feff}x0,y0,x1,y1\n1,2,3,4\n", "c.csv").unwrap();
        assert_eq!(a, vec![[1.0, 2.0]]);
        // Elsewhere it is content, and shown escaped.
        let e = csv_err("1,2,3,4\n\u{feff}1,2,3,4\n");
        assert!(e.contains("line 2: value 1 is not a number: \"\\u{feff}1,2,3,4\""), "{e}");
    }

    #[test]
    fn csv_errors_name_the_line_and_what_is_wrong() {
        let e = csv_err("1,2,3,4\n1,2,3\n");
        assert!(e.starts_with("c.csv: line 2: expected 4 comma-separated values x0,y0,x1,y1, found 3"), "{e}");
        let e = csv_err("1,2,3,4\n1,2,3,4,5,6,7\n");
        assert!(e.contains("line 2: expected 4 comma-separated values x0,y0,x1,y1, found 7"), "{e}");
        let e = csv_err("1,2,3,4\n1,2,inf,4\n");
        assert!(e.contains("line 2: value 3 is not finite"), "{e}");
        let e = csv_err("1,2,3,4\n1,2,3,x\n");
        assert!(e.contains("line 2: value 4 is not a number: \"1,2,3,x\""), "{e}");
    }

    #[test]
    fn a_huge_bad_line_is_quoted_short() {
        let line = format!("1,2,3,{}", "9".repeat(10_000_000)) + "x";
        let e = csv_err(&format!("1,2,3,4\n{line}\n"));
        assert!(e.len() < 300, "{} bytes of error", e.len());
        assert!(e.contains("line 2: value 4 is not a number: \"1,2,3,999"), "{e}");
        assert!(e.ends_with(&format!("… ({} bytes in all)", line.len())), "{e}");
        let many = format!("1,2,3,4\n{}", ",".repeat(10_000_000));
        let e = csv_err(&many);
        assert!(e.len() < 300 && e.contains("found 10000001"), "{e}");
    }

    #[test]
    fn control_characters_in_a_bad_line_are_escaped() {
        let e = csv_err("1,2,3,4\n1,2\u{7},3,4\n");
        assert!(e.contains(r#""1,2\u{7},3,4""#), "{e}");
        assert!(!e.contains('\u{7}'), "{e}");
    }

    #[test]
    fn a_batch_line_parses_and_its_intrinsics_become_k() {
        let line = r#"{"x0": [[1, 2]], "x1": [[3, 4]], "k0": [100, 200, 5, 6], "seed": 7, "note": "x"}"#;
        let p = parse_batch_line(line, "b.jsonl", 3).unwrap();
        assert_eq!((p.x0, p.x1, p.seed), (vec![[1.0, 2.0]], vec![[3.0, 4.0]], Some(7)));
        assert_eq!(p.k0, Some([[100.0, 0.0, 5.0], [0.0, 200.0, 6.0], [0.0, 0.0, 1.0]]));
        assert_eq!(p.k1, None);
    }

    #[test]
    fn batch_intrinsics_are_checked_and_the_error_names_the_line() {
        for (k, why) in [("[0, 100, 5, 5]", "fx = 0 must be positive"), ("[100, -1, 5, 5]", "fy = -1 must be positive")]
        {
            let line = format!(r#"{{"x0": [], "x1": [], "k0": {k}}}"#);
            let e = parse_batch_line(&line, "b.jsonl", 4).unwrap_err().to_string();
            assert!(e.starts_with("b.jsonl: line 4: invalid k0: "), "{e}");
            assert!(e.contains(why), "{e}");
        }
        let e = parse_batch_line(r#"{"x0": [], "x1": [], "k1": [1, 1, 0]}"#, "b.jsonl", 2).unwrap_err().to_string();
        assert!(e.starts_with("b.jsonl: line 2: "), "{e}");
        // JSON has no infinity; an overflowing literal is a parse error, not an infinite focal length.
        let e = parse_batch_line(r#"{"x0": [], "x1": [], "k1": [1e999, 1, 0, 0]}"#, "b.jsonl", 9).unwrap_err();
        assert!(e.to_string().starts_with("b.jsonl: line 9: "), "{e}");
    }

    #[test]
    fn a_huge_json_string_value_is_not_echoed_whole() {
        let line = format!(r#"{{"x0": "{}", "x1": []}}"#, "A".repeat(10_000_000));
        let e = parse_batch_line(&line, "b.jsonl", 5).unwrap_err().to_string();
        assert!(e.starts_with("b.jsonl: line 5: invalid type: string \"AAAA"), "{e}");
        assert!(e.len() < 400, "{} bytes of error", e.len());
    }

    #[test]
    fn batch_points_must_pair_up() {
        let e = parse_batch_line(r#"{"x0": [[1, 2]], "x1": []}"#, "b.jsonl", 1).unwrap_err().to_string();
        assert!(e.contains("line 1: x0 has 1 points but x1 has 0"), "{e}");
    }

    #[test]
    fn batch_lines_skip_blanks_drop_a_bom_and_count_from_one() {
        let text = "\u{feff}{\"a\":1}\r\n\n  \n{\"b\":2}\n";
        let lines: Vec<_> = batch_lines(text).collect();
        assert_eq!(lines, vec![(1, "{\"a\":1}"), (4, "{\"b\":2}")]);
    }
}
