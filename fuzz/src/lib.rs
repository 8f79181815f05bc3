//! Shared by the fuzz targets: the checks each target runs ([`checks`]), and an allocator that
//! turns any single allocation over [`MAX_ALLOCATION`] into a crash.
//!
//! libFuzzer's `-malloc_limit_mb` needs a sanitizer's malloc hooks, which a stable-Rust build
//! does not have, and `-rss_limit_mb` misses an allocation that is reserved but never touched;
//! so the limit is enforced here, on every `alloc`/`realloc`, and `-rss_limit_mb` covers the rest.

pub mod checks;

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;

/// The largest single allocation a parser may make for a fuzz input: 1 GiB.
pub const MAX_ALLOCATION: usize = 1 << 30;

struct CappedAllocator;

#[cold]
fn too_large(size: usize) -> ! {
    // No formatting machinery (it may allocate): digits by hand into a stack buffer.
    let mut digits = [0u8; 20];
    let (mut i, mut n) = (digits.len(), size);
    loop {
        i -= 1;
        digits[i] = b'0' + (n % 10) as u8;
        n /= 10;
        if n == 0 {
            break;
        }
    }
    let mut err = std::io::stderr().lock();
    let _ = err.write_all(b"==openglue-fuzz== allocation of ");
    let _ = err.write_all(&digits[i..]);
    let _ = err.write_all(b" bytes, over the 1 GiB limit\n");
    std::process::abort();
}

unsafe impl GlobalAlloc for CappedAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION {
            too_large(layout.size());
        }
        System.alloc(layout)
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION {
            too_large(layout.size());
        }
        System.alloc_zeroed(layout)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOCATION {
            too_large(new_size);
        }
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static ALLOCATOR: CappedAllocator = CappedAllocator;
