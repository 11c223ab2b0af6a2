//! No allocation per frame in steady state: a counting global allocator counts every allocation
//! in the process while the pipeline runs frames after a warm-up.
//!
//! The post stage runs the real occlusion mask and GOAPP. The model here is the stub (it writes into the slot's preallocated output), so the count
//! covers the receive (into the network input), forward-stage bookkeeping, post (upsampling, outputs), publish
//! stages and every queue. The real network allocates candle tensors in each forward pass; that
//! is measured and reported by the runtime bench (`allocations per frame`), not asserted here.

mod stub_pipeline;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use gousm_runtime::frame::FrameFormat;
use gousm_runtime::inproc::{PacedSource, RecordingSink};
use gousm_runtime::pipeline::{SinkFactory, SourceFactory};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steady_state_allocates_nothing() {
    let f = FrameFormat {
        width: 96,
        height: 48,
    };
    let (warm, measured) = (50u64, 300u64);
    let sink = RecordingSink::new(1000, (5, 5));
    let count = sink.count.clone();
    // An endless source: a bounded one can run dry before the pipeline has published the
    // frames the warm-up waits for (on a fast CPU the stub pipeline published 1 frame of 1,350,
    // the rest superseded, and the camera watchdog then stopped it).
    let source: SourceFactory = Box::new(move || Ok(Box::new(PacedSource::new(f, 0.0, None)) as _));
    let sink_f: SinkFactory = Box::new(move || Ok(Box::new(sink) as _));
    let p = stub_pipeline::start(f, source, sink_f);
    // Frames published or dropped (superseded: the source runs as fast as it can, so the
    // newest-wins path is exercised too).
    let done = || p.counters().accounted();
    let wait = |n: u64| {
        while done() < n && !p.stopping() {
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    wait(warm);
    // Steady state: every stage has handled frames (with a source this fast most accounted
    // frames are superseded in front of the forward stage, so the warm-up also waits for
    // published ones: the post and publish stages size their scratch on their first frames).
    while count.load(Ordering::SeqCst) < 20 && !p.stopping() {
        std::thread::sleep(Duration::from_millis(1));
    }
    let a0 = ALLOCS.load(Ordering::SeqCst);
    let f0 = done();
    let p0 = count.load(Ordering::SeqCst);
    wait(f0 + measured);
    // And published frames in the window too, however fast the source outruns the forward.
    while count.load(Ordering::SeqCst) < p0 + 10 && !p.stopping() {
        std::thread::sleep(Duration::from_millis(1));
    }
    let a1 = ALLOCS.load(Ordering::SeqCst);
    let f1 = done();
    let p1 = count.load(Ordering::SeqCst);
    let r = p.stop();
    assert!(r.error.is_none(), "{:?}", r.error);
    assert!(f1 - f0 >= measured - 1, "only {} frames measured", f1 - f0);
    assert!(p1 > p0, "nothing published in the window");
    assert!(a0 > 0, "the counting allocator counts nothing");
    assert_eq!(
        a1 - a0,
        0,
        "{} allocations over {} frames in steady state",
        a1 - a0,
        f1 - f0
    );
}
