//! Real roots of univariate polynomials of degree ≤ [`MAX_DEGREE`], allocation-free.
//!
//! Coefficients are in ascending order, `p(z) = c[0] + c[1] z + … + c[d] z^d`.
//!
//! Method: on an interval, the real roots of `p^(k)` (the k-th derivative) separate those of
//! `p^(k−1)` (Rolle), so starting from the linear `p^(d−1)` every level's roots are found in the
//! pieces between the previous level's roots, where the polynomial is monotone: a sign change
//! brackets exactly one root, found by Newton's method safeguarded with bisection. Roots in
//! `[−1, 1]` are searched on `p`, the others on the reversed polynomial. A multiple root is
//! reported once; a double root without a sign change (a touching point) is only reported as a
//! near-double candidate.

/// Largest supported degree.
pub const MAX_DEGREE: usize = 10;

/// `p(z)` by Horner's rule.
#[inline]
pub fn eval(c: &[f64], z: f64) -> f64 {
    let mut v = 0.0;
    for a in c.iter().rev() {
        v = v * z + a;
    }
    v
}

/// `(p(z), p'(z))` by Horner's rule.
#[inline]
fn eval_d(c: &[f64], z: f64) -> (f64, f64) {
    let (mut v, mut d) = (0.0, 0.0);
    for a in c.iter().rev() {
        d = d * z + v;
        v = v * z + a;
    }
    (v, d)
}

/// The root of `c` in `[lo, hi]` given `p(lo) = flo`, `p(hi) = fhi` of opposite signs, to the
/// absolute tolerance `tol`: Newton's method, with a bisection step whenever Newton would leave the
/// bracket or not halve the step.
fn bracketed_root(c: &[f64], mut lo: f64, mut hi: f64, flo: f64, tol: f64) -> f64 {
    // Orient so that p(lo) < 0 < p(hi).
    if flo > 0.0 {
        std::mem::swap(&mut lo, &mut hi);
    }
    let mut x = 0.5 * (lo + hi);
    let mut dx_old = (hi - lo).abs();
    let mut dx = dx_old;
    for _ in 0..100 {
        let (f, d) = eval_d(c, x);
        if f == 0.0 {
            return x;
        }
        if f < 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        let nx = x - f / d;
        let newton_ok = nx.is_finite() && (nx - lo) * (nx - hi) < 0.0 && (2.0 * f).abs() <= (dx_old * d).abs();
        dx_old = dx;
        let next = if newton_ok { nx } else { 0.5 * (lo + hi) };
        dx = (next - x).abs();
        if dx <= tol || (hi - lo).abs() <= tol {
            return next;
        }
        x = next;
    }
    x
}

/// Absolute tolerance of the roots on `[−1, 1]` (the last digits are left to the caller's polish).
const ROOT_TOL: f64 = 1e-14;
/// Tolerance of the derivatives' roots, which only bound the monotone pieces.
const CRITICAL_TOL: f64 = 1e-7;

/// Roots of `p` (ascending coefficients `c`, `c[d] ≠ 0`, `d ≥ 1`) in `[lo, hi]`, increasing,
/// into `roots`; returns their number. When `near_tol > 0`, also writes to `near` (returning their
/// number second) the critical points of `p` inside `(lo, hi)` where `|p| ≤ near_tol · Σ|c_i||z|^i`:
/// near-double roots, which rounding can turn into complex pairs.
fn roots_in(c: &[f64], lo: f64, hi: f64, near_tol: f64, roots: &mut [f64], near: &mut [f64]) -> (usize, usize) {
    let d = c.len() - 1;
    // der[k][..=d-k] is the k-th derivative.
    let mut der = [[0.0f64; MAX_DEGREE + 1]; MAX_DEGREE + 1];
    der[0][..=d].copy_from_slice(c);
    for k in 1..d {
        for i in 0..=(d - k) {
            der[k][i] = der[k - 1][i + 1] * (i + 1) as f64;
        }
    }
    let mut cur = [0.0f64; MAX_DEGREE];
    let mut nr = 0usize;
    {
        let l = &der[d - 1];
        let r = -l[0] / l[1];
        if r.is_finite() && r > lo && r < hi {
            cur[0] = r;
            nr = 1;
        }
    }
    let mut nnear = 0usize;
    let mut next = [0.0f64; MAX_DEGREE];
    for k in (0..d.saturating_sub(1)).rev() {
        let p = &der[k][..=(d - k)];
        let mut nn = 0usize;
        let mut a = lo;
        let mut fa = eval(p, a);
        for j in 0..=nr {
            let b = if j < nr { cur[j] } else { hi };
            let fb = eval(p, b);
            if fa == 0.0 {
                if nn == 0 || next[nn - 1] != a {
                    next[nn] = a;
                    nn += 1;
                }
            } else if fb != 0.0 && (fa < 0.0) != (fb < 0.0) {
                next[nn] = bracketed_root(p, a, b, fa, if k == 0 { ROOT_TOL } else { CRITICAL_TOL });
                nn += 1;
            }
            if k == 0 && near_tol > 0.0 && j > 0 && fa != 0.0 {
                // `a` is a critical point of p.
                let scale: f64 = c.iter().rev().fold(0.0, |v, x| v * a.abs() + x.abs());
                if fa.abs() <= near_tol * scale && nnear < near.len() {
                    near[nnear] = a;
                    nnear += 1;
                }
            }
            a = b;
            fa = fb;
        }
        if fa == 0.0 && (nn == 0 || next[nn - 1] != a) {
            next[nn] = a;
            nn += 1;
        }
        cur[..nn].copy_from_slice(&next[..nn]);
        nr = nn;
    }
    if d == 1 {
        // cur holds the root of the linear polynomial itself (open interval), or none.
        let r = -c[0] / c[1];
        nr = 0;
        if r.is_finite() && r >= lo && r <= hi {
            cur[0] = r;
            nr = 1;
        }
    }
    let nr = nr.min(roots.len());
    roots[..nr].copy_from_slice(&cur[..nr]);
    (nr, nnear)
}

/// Real roots of `p` (ascending coefficients, `c.len() ≤ MAX_DEGREE + 1`) into `out`, in no
/// particular order; returns their number. Roots in `[−1, 1]` are found on `p`, the others as
/// reciprocals of the roots in `(−1, 1)` of the reversed polynomial `z^d p(1/z)`, so no coefficient
/// scaling or root bound is needed. With `near_tol > 0` near-double roots (see [`roots_in`]) are
/// reported too, after the roots. Returns `(number of roots, number of near-double candidates)`.
/// A zero or non-finite polynomial has no roots.
pub fn real_roots_near(c: &[f64], near_tol: f64, out: &mut [f64; 2 * MAX_DEGREE]) -> (usize, usize) {
    assert!(c.len() <= MAX_DEGREE + 1, "degree above {MAX_DEGREE}");
    let cmax = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if cmax == 0.0 || !c.iter().all(|v| v.is_finite()) {
        return (0, 0);
    }
    let mut buf = [0.0f64; MAX_DEGREE + 1];
    let (mut roots, mut near) = ([0.0f64; MAX_DEGREE], [0.0f64; MAX_DEGREE]);
    let (mut n_out, mut near_all) = (0usize, [0.0f64; 2 * MAX_DEGREE]);
    let mut n_near = 0usize;
    // Inner: p on [−1, 1].
    let (first, last) = (c.iter().position(|v| *v != 0.0).unwrap_or(0), c.iter().rposition(|v| *v != 0.0).unwrap_or(0));
    if first > 0 {
        out[n_out] = 0.0; // z = 0 is a root
        n_out += 1;
    }
    for (reversed, (lo, hi)) in [(false, (-1.0, 1.0)), (true, (-1.0, 1.0))] {
        // p(z) / z^first has the same nonzero roots; reversed: w^(last-first) p(1/w) / w^... .
        let d = last - first;
        if d == 0 {
            break;
        }
        for i in 0..=d {
            buf[i] = if reversed { c[last - i] } else { c[first + i] } / cmax;
        }
        let (nr, nn) = roots_in(&buf[..=d], lo, hi, near_tol, &mut roots, &mut near);
        for &r in &roots[..nr] {
            if !reversed {
                out[n_out] = r;
                n_out += 1;
            } else if r.abs() < 1.0 && r != 0.0 {
                out[n_out] = 1.0 / r;
                n_out += 1;
            }
        }
        for &r in &near[..nn] {
            if !reversed {
                near_all[n_near] = r;
                n_near += 1;
            } else if r.abs() < 1.0 && r != 0.0 {
                near_all[n_near] = 1.0 / r;
                n_near += 1;
            }
        }
    }
    let extra = n_near.min(2 * MAX_DEGREE - n_out);
    out[n_out..n_out + extra].copy_from_slice(&near_all[..extra]);
    (n_out, extra)
}

/// Real roots of `p` (see [`real_roots_near`]), without near-double candidates.
pub fn real_roots(c: &[f64], out: &mut [f64; 2 * MAX_DEGREE]) -> usize {
    real_roots_near(c, 0.0, out).0
}

/// Product of polynomials `a` (degree `da`) and `b` (degree `db`) into `out[..=da+db]`.
#[inline]
pub fn mul_into(a: &[f64], b: &[f64], out: &mut [f64]) {
    out[..a.len() + b.len() - 1].iter_mut().for_each(|v| *v = 0.0);
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
}
