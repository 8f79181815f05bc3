//! Real roots of univariate polynomials of degree ≤ [`MAX_DEGREE`], allocation-free: by derivative
//! bracketing ([`real_roots`], [`real_roots_near`]) or by a Sturm sequence ([`real_roots_sturm`],
//! faster, used inside RANSAC).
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
pub(crate) const MAX_DEGREE: usize = 10;

/// `p(z)` by Horner's rule.
#[inline]
pub(crate) fn eval(c: &[f64], z: f64) -> f64 {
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

/// `(p(z), p'(z), p''(z), Σ|c_i||z|^i)` by Horner's rule (four independent chains in one loop).
#[inline]
fn eval_d2(c: &[f64], z: f64) -> (f64, f64, f64, f64) {
    let (mut v, mut d, mut dd, mut s) = (0.0, 0.0, 0.0, 0.0);
    let az = z.abs();
    for a in c.iter().rev() {
        dd = dd * z + d;
        d = d * z + v;
        v = v * z + a;
        s = s * az + a.abs();
    }
    (v, d, 2.0 * dd, s)
}

/// The root of `c` (degree `d = c.len() − 1`) in the isolating interval `[lo, hi]` (`p(lo) = flo`,
/// `p(hi)` of the opposite sign): Laguerre's method (cubically convergent near a simple root, with
/// a large basin), Newton's step where Laguerre's square root is of a negative number or leaves the
/// shrinking bracket, bisection where Newton's does too. Stops at a step below 1e-15 relative or
/// when `|p(x)|` is within Horner's rounding error bound `4 d ε Σ|c_i||x|^i` (an ill-conditioned
/// root cannot be located better; iterating on would chase rounding noise).
#[inline]
fn bracketed_root_laguerre(c: &[f64], mut lo: f64, mut hi: f64, flo: f64) -> f64 {
    if flo > 0.0 {
        std::mem::swap(&mut lo, &mut hi);
    }
    let n = (c.len() - 1) as f64;
    let mut x = 0.5 * (lo + hi);
    for _ in 0..100 {
        let (f, d1, d2, scale) = eval_d2(c, x);
        // |p(x)| at the level of Horner's rounding error: x is as good as the coefficients allow.
        if f.abs() <= 4.0 * n * f64::EPSILON * scale {
            return x;
        }
        if f < 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        let disc = (n - 1.0) * ((n - 1.0) * d1 * d1 - n * f * d2);
        let step = if disc >= 0.0 {
            let sq = disc.sqrt();
            let den = if d1 >= 0.0 { d1 + sq } else { d1 - sq };
            n * f / den
        } else {
            f / d1
        };
        let mut nx = x - step;
        if !(nx.is_finite() && (nx - lo) * (nx - hi) < 0.0) {
            nx = x - f / d1;
        }
        let next = if nx.is_finite() && (nx - lo) * (nx - hi) < 0.0 { nx } else { 0.5 * (lo + hi) };
        let t = 1e-15 * next.abs();
        if (next - x).abs() <= t || (hi - lo).abs() <= t {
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
pub(crate) fn real_roots_near(c: &[f64], near_tol: f64, out: &mut [f64; 2 * MAX_DEGREE]) -> (usize, usize) {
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
        // A root of the reversed polynomial is 1/x; |x| > 1 there (the rest came from the direct pass).
        let original = |r: f64| match reversed {
            false => Some(r),
            true => (r.abs() < 1.0 && r != 0.0).then(|| 1.0 / r),
        };
        for x in roots[..nr].iter().filter_map(|&r| original(r)) {
            out[n_out] = x;
            n_out += 1;
        }
        for x in near[..nn].iter().filter_map(|&r| original(r)) {
            near_all[n_near] = x;
            n_near += 1;
        }
    }
    let extra = n_near.min(2 * MAX_DEGREE - n_out);
    out[n_out..n_out + extra].copy_from_slice(&near_all[..extra]);
    (n_out, extra)
}

/// Real roots of `p` (see [`real_roots_near`]), without near-double candidates.
pub(crate) fn real_roots(c: &[f64], out: &mut [f64; 2 * MAX_DEGREE]) -> usize {
    real_roots_near(c, 0.0, out).0
}

// ---- Sturm sequences ---------------------------------------------------------------------------

/// The Sturm sequence `s₀ = p`, `s₁ = p'`, `s_{k+1} = −rem(s_{k−1}, s_k)` of a polynomial of degree
/// `d`, each member scaled to a leading coefficient of modulus 1 (positive scaling keeps the sign
/// variations). Only generic sequences are represented: each remainder has degree exactly one less
/// than its divisor, so `s_k` has degree `d − k`. Members are evaluated by Horner's rule (the
/// three-term recurrence would lose the sign of small members to cancellation).
struct Sturm {
    d: usize,
    /// `s[k][..=d−k]`, ascending; `s[0]` is `p` scaled to a unit leading coefficient.
    s: [[f64; MAX_DEGREE + 1]; MAX_DEGREE + 1],
}

/// A remainder whose leading coefficient is below this fraction of its largest coefficient (or
/// of the dividend's) counts as a degree drop: the sequence is not generic.
const STURM_DEGENERATE: f64 = 1e-12;

impl Sturm {
    /// The sequence of `c` (ascending, degree `d = c.len() − 1 ≥ 2`, `c[d] ≠ 0`), or `None` when it
    /// is not generic.
    fn new(c: &[f64]) -> Option<Sturm> {
        let d = c.len() - 1;
        let inv = 1.0 / c[d];
        let mut s = Sturm { d, s: [[0.0; MAX_DEGREE + 1]; MAX_DEGREE + 1] };
        for i in 0..=d {
            s.s[0][i] = c[i] * inv;
        }
        for i in 0..d {
            s.s[1][i] = s.s[0][i + 1] * (i + 1) as f64 / d as f64;
        }
        for k in 1..d {
            let n = d - k; // degree of s_k
            let (prev, cur) = (&s.s[k - 1], &s.s[k]);
            let a = prev[n + 1] / cur[n];
            let b = (prev[n] - a * cur[n - 1]) / cur[n];
            // r = s_{k−1} − (a x + b) s_k, degree ≤ n − 1.
            let mut r = [0.0f64; MAX_DEGREE + 1];
            let (mut rmax, mut pmax) = (0.0f64, 0.0f64);
            for i in 0..n {
                let xc = if i > 0 { cur[i - 1] } else { 0.0 };
                r[i] = prev[i] - a * xc - b * cur[i];
                rmax = rmax.max(r[i].abs());
                pmax = pmax.max(prev[i].abs());
            }
            let lead = r[n - 1];
            if !(lead.abs() > STURM_DEGENERATE * rmax.max(pmax)) || !lead.is_finite() {
                return None;
            }
            let scale = -1.0 / lead.abs();
            for i in 0..n {
                s.s[k + 1][i] = r[i] * scale;
            }
        }
        Some(s)
    }

    /// `(number of sign changes of the sequence at x, p(x))`, for the sequence of degree `D`
    /// (`D == self.d`; a constant, so every member's Horner loop has a fixed length and the eleven
    /// evaluations of the usual degree-10 case interleave).
    #[inline]
    fn variations<const D: usize>(&self, x: f64) -> (u32, f64) {
        let v0 = eval(&self.s[0][..=D], x);
        let mut last = v0;
        let mut count = 0u32;
        for k in 1..=D {
            let v = eval(&self.s[k][..=(D - k)], x);
            if v != 0.0 {
                count += u32::from(last != 0.0 && (last < 0.0) != (v < 0.0));
                last = v;
            }
        }
        (count, v0)
    }

    /// Sign changes of the sequence at `+∞` (`negative` false) or `−∞`: of the leading
    /// coefficients, each of modulus 1, times `(−1)^deg` at `−∞`. Sturm's count only changes at roots
    /// of `p`, so these equal the counts at the root bound, without evaluating the sequence there.
    fn variations_at_infinity(&self, negative: bool) -> u32 {
        let d = self.d;
        let sign = |k: usize| {
            let lead = self.s[k][d - k];
            if negative && (d - k) % 2 == 1 {
                -lead
            } else {
                lead
            }
        };
        (1..=d).map(|k| u32::from((sign(k - 1) < 0.0) != (sign(k) < 0.0))).sum()
    }
}

/// A power of two bounding the moduli of the roots of the monic `p` (ascending, degree `d`):
/// Fujiwara's `2 max(|a_{d−1}|, |a_{d−2}|^{1/2}, …, |a_0 / 2|^{1/d})`, each term rounded up to a
/// power of two.
fn root_bound_pow2(p: &[f64], d: usize) -> f64 {
    let mut e_max = i32::MIN;
    for i in 1..=d {
        let mut v = p[d - i].abs();
        if i == d {
            v *= 0.5;
        }
        if v == 0.0 {
            continue;
        }
        // v < 2^e with e = floor(log2 v) + 1; v^(1/i) < 2^ceil(e / i).
        let e = v.log2().floor() as i32 + 1;
        e_max = e_max.max(e.div_euclid(i as i32) + i32::from(e.rem_euclid(i as i32) != 0));
    }
    if e_max == i32::MIN {
        return 1.0;
    }
    2f64.powi(e_max + 1)
}

/// Real roots of `p` (ascending coefficients `c`, `c.len() ≤ MAX_DEGREE + 1`) by a Sturm sequence:
/// the roots are isolated by bisection on sign-variation counts inside Fujiwara's bound (geometric
/// splits on wide one-signed intervals, [`split_point`]), then found
/// by safeguarded Laguerre iteration on each isolating interval where `p` changes sign.
/// A multiple root, or a cluster the bisection cannot separate within 60 halvings, is reported once
/// (a root of even multiplicity, without a sign change, is not reported). Falls back to
/// [`real_roots`] when the Sturm sequence is not generic (a remainder drops more than one degree)
/// or the bound is out of range. Into `out` in increasing order; returns their number.
pub(crate) fn real_roots_sturm(c: &[f64], out: &mut [f64; 2 * MAX_DEGREE]) -> usize {
    let n = sturm_unsorted(c, out);
    // Insertion sort (the fallback's order is arbitrary; Sturm's is already increasing).
    for i in 1..n {
        let mut j = i;
        while j > 0 && out[j - 1] > out[j] {
            out.swap(j - 1, j);
            j -= 1;
        }
    }
    n
}

fn sturm_unsorted(c: &[f64], out: &mut [f64; 2 * MAX_DEGREE]) -> usize {
    assert!(c.len() <= MAX_DEGREE + 1, "degree above {MAX_DEGREE}");
    if !c.iter().all(|v| v.is_finite()) {
        return 0;
    }
    let Some(last) = c.iter().rposition(|v| *v != 0.0) else { return 0 };
    let first = c.iter().position(|v| *v != 0.0).unwrap_or(0);
    let d = last - first;
    if d <= 1 || c[first] == 0.0 {
        return real_roots(c, out);
    }
    let q = &c[first..=last];
    let Some(st) = Sturm::new(q) else { return real_roots(c, out) };
    let bound = root_bound_pow2(&st.s[0], d);
    if !(bound <= 2f64.powi(90)) {
        return real_roots(c, out);
    }
    let mut n = 0usize;
    if first > 0 {
        out[n] = 0.0;
        n += 1;
    }
    // One instance per degree: the fixed lengths let the compiler unroll every polynomial loop.
    n + match d {
        2 => isolate::<2>(&st, bound, &mut out[n..]),
        3 => isolate::<3>(&st, bound, &mut out[n..]),
        4 => isolate::<4>(&st, bound, &mut out[n..]),
        5 => isolate::<5>(&st, bound, &mut out[n..]),
        6 => isolate::<6>(&st, bound, &mut out[n..]),
        7 => isolate::<7>(&st, bound, &mut out[n..]),
        8 => isolate::<8>(&st, bound, &mut out[n..]),
        9 => isolate::<9>(&st, bound, &mut out[n..]),
        _ => isolate::<10>(&st, bound, &mut out[n..]),
    }
}

/// Where [`isolate`] splits `(lo, hi)`: the midpoint, except for an interval on one side of zero
/// spanning more than a factor 4 beyond `|z| = 1/4`, which is split at the geometric mean of its
/// ends (the inner end raised to 1/4). The root bound is a power of two often far above the roots,
/// which mostly lie within a few units of zero; halving from it would spend one step per factor 2
/// of the bound, geometric splitting one per factor 2 of its logarithm.
#[inline]
fn split_point(lo: f64, hi: f64) -> f64 {
    const INNER: f64 = 0.25;
    if lo >= 0.0 && hi > 4.0 * lo.max(INNER) {
        (lo.max(INNER) * hi).sqrt()
    } else if hi <= 0.0 && lo < 4.0 * hi.min(-INNER) {
        -(hi.min(-INNER) * lo).sqrt()
    } else {
        0.5 * (lo + hi)
    }
}

/// The real roots of the Sturm sequence `st` of degree `D` inside `(−bound, bound)` (which holds
/// them all) into `out`, increasing; returns their number.
fn isolate<const D: usize>(st: &Sturm, bound: f64, out: &mut [f64]) -> usize {
    debug_assert_eq!(st.d, D);
    let p = &st.s[0][..=D];
    // Depth-first bisection; an interval is (lo, hi, V(lo), V(hi), p(lo), p(hi), depth).
    let (vlo, vhi) = (st.variations_at_infinity(true), st.variations_at_infinity(false));
    let mut stack = [(0.0f64, 0.0f64, 0u32, 0u32, 0.0f64, 0.0f64, 0u32); 64];
    let mut top = 0usize;
    if vlo > vhi {
        stack[0] = (-bound, bound, vlo, vhi, eval(p, -bound), eval(p, bound), 0);
        top = 1;
    }
    // Roots are emitted in decreasing order (upper half first is pushed last); reversed at the end.
    let mut n = 0usize;
    while top > 0 {
        top -= 1;
        let (lo, hi, vl, vh, fl, fh, depth) = stack[top];
        let count = vl - vh;
        if count == 1 {
            if fl != 0.0 && fh != 0.0 && (fl < 0.0) != (fh < 0.0) {
                out[n] = bracketed_root_laguerre(p, lo, hi, fl);
                n += 1;
            } else if fh == 0.0 {
                out[n] = hi;
                n += 1;
            }
            continue;
        }
        let mid = split_point(lo, hi);
        if depth >= 60 || mid <= lo || mid >= hi {
            out[n] = mid;
            n += 1;
            continue;
        }
        let (vm, fm) = st.variations::<D>(mid);
        // Lower half pushed first, so the upper one is processed first.
        if vl > vm && top < stack.len() {
            stack[top] = (lo, mid, vl, vm, fl, fm, depth + 1);
            top += 1;
        }
        if vm > vh && top < stack.len() {
            stack[top] = (mid, hi, vm, vh, fm, fh, depth + 1);
            top += 1;
        }
        if n >= out.len() {
            break;
        }
    }
    out[..n].reverse();
    n
}

/// Product of polynomials `a` (degree `da`) and `b` (degree `db`) into `out[..=da+db]`.
#[inline]
pub(crate) fn mul_into(a: &[f64], b: &[f64], out: &mut [f64]) {
    out[..a.len() + b.len() - 1].iter_mut().for_each(|v| *v = 0.0);
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    /// Ascending coefficients of `∏ (z − rᵢ) · ∏ (z² − 2 aⱼ z + aⱼ² + bⱼ²)` (real roots `rᵢ`, complex
    /// pairs `aⱼ ± i bⱼ`), scaled by `s`.
    fn poly_from_roots(real: &[f64], complex: &[(f64, f64)], s: f64) -> Vec<f64> {
        let mut c = vec![s];
        let mul = |c: &Vec<f64>, f: &[f64]| {
            let mut o = vec![0.0; c.len() + f.len() - 1];
            for (i, a) in c.iter().enumerate() {
                for (j, b) in f.iter().enumerate() {
                    o[i + j] += a * b;
                }
            }
            o
        };
        for &r in real {
            c = mul(&c, &[-r, 1.0]);
        }
        for &(a, b) in complex {
            c = mul(&c, &[a * a + b * b, -2.0 * a, 1.0]);
        }
        c
    }

    /// The Sturm root finder finds every real root of degree-2..10 polynomials with well-separated
    /// roots (moduli 1e-3..1e3, complex pairs mixed in) to 1e-6 relative (the conditioning of the
    /// rounded coefficients), none spurious, and the same roots as the derivative-bracketing finder to
    /// 1e-9 relative.
    #[test]
    fn sturm_roots_match_known_roots() {
        let mut rng = SplitMix64(77);
        for case in 0..5000 {
            let deg = 2 + case % 9;
            let n_complex = rng.range(0.0, (deg / 2) as f64 + 0.999) as usize;
            let n_real = deg - 2 * n_complex;
            let mag = |rng: &mut SplitMix64| {
                let m = 10f64.powf(rng.range(-3.0, 3.0));
                if rng.range(0.0, 1.0) < 0.5 {
                    -m
                } else {
                    m
                }
            };
            let mut real: Vec<f64> = Vec::new();
            while real.len() < n_real {
                let r = mag(&mut rng);
                if real.iter().all(|q| (q - r).abs() > 1e-2 * q.abs().max(r.abs())) {
                    real.push(r);
                }
            }
            let complex: Vec<(f64, f64)> = (0..n_complex)
                .map(|_| (mag(&mut rng), rng.range(0.1, 1.0) * 10f64.powf(rng.range(-2.0, 2.0))))
                .collect();
            let c = poly_from_roots(&real, &complex, 10f64.powf(rng.range(-5.0, 5.0)));
            let mut out = [0.0; 2 * MAX_DEGREE];
            let n = real_roots_sturm(&c, &mut out);
            let mut old = [0.0; 2 * MAX_DEGREE];
            let n_old = real_roots(&c, &mut old);
            let found = &out[..n];
            assert!(found.windows(2).all(|w| w[0] <= w[1]), "case {case}: not increasing {found:?}");
            for r in &real {
                assert!(
                    found.iter().any(|f| (f - r).abs() <= 1e-6 * r.abs()),
                    "case {case}: root {r} missed, found {found:?} (real {real:?}, complex {complex:?})"
                );
            }
            assert_eq!(n, n_real, "case {case}: {found:?} vs {real:?}");
            assert_eq!(n, n_old, "case {case}: sturm {found:?}, bracketing {:?}", &old[..n_old]);
            for o in &old[..n_old] {
                assert!(found.iter().any(|f| (f - o).abs() <= 1e-9 * o.abs()), "case {case}: {o} vs {found:?}");
            }
        }
        // Degenerate inputs: zero, constant, linear, a zero root, a double root.
        let mut out = [0.0; 2 * MAX_DEGREE];
        assert_eq!(real_roots_sturm(&[0.0; 11], &mut out), 0);
        assert_eq!(real_roots_sturm(&[3.0], &mut out), 0);
        assert_eq!(real_roots_sturm(&[2.0, -4.0], &mut out), 1);
        assert!((out[0] - 0.5).abs() < 1e-15);
        assert_eq!(real_roots_sturm(&[0.0, -1.0, 0.0, 1.0], &mut out), 3); // z³ − z
        let mut r = out[..3].to_vec();
        r.sort_by(f64::total_cmp);
        assert!((r[0] + 1.0).abs() < 1e-14 && r[1].abs() < 1e-14 && (r[2] - 1.0).abs() < 1e-14, "{r:?}");
        let n = real_roots_sturm(&poly_from_roots(&[2.0, 2.0, -1.0], &[], 1.0), &mut out);
        assert!(out[..n].iter().any(|v| (v + 1.0).abs() < 1e-12), "{:?}", &out[..n]);
    }
}
