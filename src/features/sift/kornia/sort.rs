//! PyTorch's CPU `argsort(stable=False)`, which OpenGlue's `run_nms` uses to pick one detection per
//! rounded pixel.
//!
//! PyTorch sorts `(key, index)` pairs with `std::sort` and the comparator `a.key < b.key`
//! (NaN last); built with libstdc++, that is introsort: median-of-three quicksort (pivot the median
//! of elements 1, n/2 and n−1 moved to the front, unguarded Hoare partition) down to ranges of
//! ≤ 16, heapsort below a recursion depth of `2⌊log₂ n⌋`, and a final insertion sort. The order
//! of equal keys is a deterministic function of the input order, and this module reproduces it
//! (checked against `torch.argsort` on arrays with many ties). It matters because the keys
//! `h·x + y + (1 − ŝ)` are rounded to f32, so detections at one pixel whose responses are close
//! tie, and PyTorch then keeps whichever comes first.

#[inline]
fn less(a: (f32, usize), b: (f32, usize)) -> bool {
    (!a.0.is_nan() && b.0.is_nan()) || a.0 < b.0
}

fn unguarded_linear_insert(v: &mut [(f32, usize)], mut last: usize) {
    let val = v[last];
    let mut next = last - 1;
    while less(val, v[next]) {
        v[last] = v[next];
        last = next;
        next -= 1;
    }
    v[last] = val;
}

fn insertion_sort(v: &mut [(f32, usize)], first: usize, last: usize) {
    if first == last {
        return;
    }
    for i in first + 1..last {
        if less(v[i], v[first]) {
            let val = v[i];
            v.copy_within(first..i, first + 1);
            v[first] = val;
        } else {
            unguarded_linear_insert(v, i);
        }
    }
}

fn move_median_to_first(v: &mut [(f32, usize)], result: usize, a: usize, b: usize, c: usize) {
    let s = if less(v[a], v[b]) {
        if less(v[b], v[c]) {
            b
        } else if less(v[a], v[c]) {
            c
        } else {
            a
        }
    } else if less(v[a], v[c]) {
        a
    } else if less(v[b], v[c]) {
        c
    } else {
        b
    };
    v.swap(result, s);
}

fn unguarded_partition(v: &mut [(f32, usize)], mut first: usize, mut last: usize, pivot: usize) -> usize {
    loop {
        while less(v[first], v[pivot]) {
            first += 1;
        }
        last -= 1;
        while less(v[pivot], v[last]) {
            last -= 1;
        }
        if first >= last {
            return first;
        }
        v.swap(first, last);
        first += 1;
    }
}

fn adjust_heap(v: &mut [(f32, usize)], base: usize, mut hole: usize, len: usize, value: (f32, usize)) {
    let top = hole;
    let mut second = hole;
    while second < (len - 1) / 2 {
        second = 2 * (second + 1);
        if less(v[base + second], v[base + second - 1]) {
            second -= 1;
        }
        v[base + hole] = v[base + second];
        hole = second;
    }
    if len & 1 == 0 && second == (len - 2) / 2 {
        second = 2 * (second + 1);
        v[base + hole] = v[base + second - 1];
        hole = second - 1;
    }
    // push_heap
    let mut parent = hole.wrapping_sub(1) / 2;
    while hole > top && less(v[base + parent], value) {
        v[base + hole] = v[base + parent];
        hole = parent;
        parent = hole.wrapping_sub(1) / 2;
    }
    v[base + hole] = value;
}

/// libstdc++'s `__partial_sort(first, last, last)`: make_heap then sort_heap.
fn heap_sort(v: &mut [(f32, usize)], first: usize, last: usize) {
    let len = last - first;
    if len < 2 {
        return;
    }
    let mut parent = (len - 2) / 2;
    loop {
        let value = v[first + parent];
        adjust_heap(v, first, parent, len, value);
        if parent == 0 {
            break;
        }
        parent -= 1;
    }
    let mut end = last;
    while end - first > 1 {
        end -= 1;
        let value = v[end];
        v[end] = v[first];
        adjust_heap(v, first, 0, end - first, value);
    }
}

fn introsort_loop(v: &mut [(f32, usize)], first: usize, mut last: usize, mut depth: usize) {
    while last - first > 16 {
        if depth == 0 {
            heap_sort(v, first, last);
            return;
        }
        depth -= 1;
        let mid = first + (last - first) / 2;
        move_median_to_first(v, first, first + 1, mid, last - 1);
        let cut = unguarded_partition(v, first + 1, last, first);
        introsort_loop(v, cut, last, depth);
        last = cut;
    }
}

/// The permutation `torch.argsort(keys)` returns on the CPU (ascending, `stable=False`).
pub fn argsort_unstable(keys: &[f32]) -> Vec<usize> {
    let mut v: Vec<(f32, usize)> = keys.iter().cloned().zip(0..).collect();
    let n = v.len();
    if n > 1 {
        let lg = (usize::BITS - 1 - n.leading_zeros()) as usize;
        introsort_loop(&mut v, 0, n, 2 * lg);
        if n > 16 {
            insertion_sort(&mut v, 0, 16);
            for i in 16..n {
                unguarded_linear_insert(&mut v, i);
            }
        } else {
            insertion_sort(&mut v, 0, n);
        }
    }
    v.into_iter().map(|p| p.1).collect()
}
