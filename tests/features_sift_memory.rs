//! The memory layout of sift-opencv's scale space, counted by a global allocator (heap bytes
//! live at once, not RSS, so it does not depend on the machine or its load).
//!
//! OpenCV's layout (all `L + 3` Gaussians and `L + 2` DoG planes of every octave) would hold
//! more than 10 planes of the doubled image; the extraction keeps at most six at once (an
//! octave's Gaussians while its extrema are found), see `features::sift::opencv::Pyramid`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use openglue::features::sift::{sift_opencv, SiftOpencvConfig};
use openglue::GrayImage;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            grow(layout.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            grow(layout.size());
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
            grow(new_size);
        }
        p
    }
}

fn grow(bytes: usize) {
    let live = LIVE.fetch_add(bytes, Ordering::SeqCst) + bytes;
    PEAK.fetch_max(live, Ordering::SeqCst);
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// A 2048×2048 photo-like texture: its doubled plane (2²⁴ pixels) takes the banded blur, as a
/// 12-megapixel photo's does. On 2 threads the peak heap growth during the extraction is six
/// doubled planes plus the work units' scratch and the candidates (measured: 6.26 planes).
#[test]
fn sift_opencv_holds_at_most_six_doubled_planes() {
    let (w, h) = (2048, 2048);
    let mut state = 0x2545_f491_u32;
    let mut pixels = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            // Smooth structure at several scales plus a little noise: keypoints in every octave.
            let (fx, fy) = (x as f32, y as f32);
            let v = 128.0 + 60.0 * ((fx * 0.05).sin() * (fy * 0.031).cos()) + 40.0 * ((fx + fy) * 0.007).sin();
            pixels.push((v + (state % 16) as f32).clamp(0.0, 255.0).round());
        }
    }
    let image = GrayImage { width: w, height: h, pixels };
    let before = LIVE.load(Ordering::SeqCst);
    PEAK.store(before, Ordering::SeqCst);
    // Each running work unit has its own band of blur rows: fix the thread count.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let f = pool.install(|| sift_opencv(&image, &SiftOpencvConfig::default())).unwrap();
    let growth = PEAK.load(Ordering::SeqCst) - before;
    assert_eq!(f.keypoints.len(), 2048, "the texture should give plenty of keypoints");
    let plane = 4 * w * h * std::mem::size_of::<f32>();
    let planes = growth as f64 / plane as f64;
    assert!(planes <= 6.5, "peak heap growth {growth} bytes = {planes:.2} doubled planes, expected ≤ 6.5");
    // Everything but the features (2048 × 128 descriptor values, ~1.3 MB in all) is freed again.
    let left = LIVE.load(Ordering::SeqCst) - before;
    assert!(left <= 4 << 20, "{left} bytes left allocated after the extraction");
}
