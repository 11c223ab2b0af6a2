//! No allocation per frame in steady state at the iceoryx2 ends too: the pipeline receives from
//! `IpcFrameSource` and publishes through `IpcDisparitySink`, over real shared memory, while a
//! camera thread and a consumer thread of this test (whose own allocations are not counted:
//! they stand in for other processes) publish frames and drain the disparity. A counting global
//! allocator counts every allocation of every other thread: the pipeline's stages, the
//! iceoryx2 receive and loan/publish paths, the queues. One allocation per frame remains, inside
//! iceoryx2's loan (see the last assertion).

mod stub_pipeline;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use gousm_ipc::{
    DisparitySubscriber, FrameGeometry, FramePublisher, ServiceNames, WakeMode, create_node,
};
use gousm_runtime::frame::FrameFormat;
use gousm_runtime::ipc_io::ipc_ends;

struct Counting;

/// Allocations in the publish stage's thread, and in every other counted thread.
static PUBLISH_ALLOCS: AtomicU64 = AtomicU64::new(0);
static OTHER_ALLOCS: AtomicU64 = AtomicU64::new(0);

/// What a thread is, for the count.
#[derive(Clone, Copy, PartialEq)]
enum Role {
    Unknown,
    /// Stands in for the camera or consumer process: not counted.
    OtherProcess,
    /// The pipeline's publish stage (thread name `gousm-publish`).
    Publish,
    Other,
}

thread_local! {
    static ROLE: Cell<Role> = const { Cell::new(Role::Unknown) };
    static LOOKING: Cell<bool> = const { Cell::new(false) };
}

/// The calling thread's role, from its name the first time (a lookup that may allocate; the
/// guard keeps it from recursing, and it happens in the warm-up).
fn role() -> Role {
    let r = ROLE.try_with(Cell::get).unwrap_or(Role::Other);
    if r != Role::Unknown || LOOKING.try_with(Cell::get).unwrap_or(true) {
        return if r == Role::Unknown { Role::Other } else { r };
    }
    LOOKING.set(true);
    let r = if std::thread::current().name() == Some("gousm-publish") {
        Role::Publish
    } else {
        Role::Other
    };
    ROLE.set(r);
    LOOKING.set(false);
    r
}

fn count() {
    match role() {
        Role::Publish => PUBLISH_ALLOCS.fetch_add(1, Ordering::Relaxed),
        Role::OtherProcess => 0,
        _ => OTHER_ALLOCS.fetch_add(1, Ordering::Relaxed),
    };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const W: u32 = 96;
const H: u32 = 48;

/// The camera process: a frame every 2 ms until `stop`.
fn camera(prefix: String, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        ROLE.set(Role::OtherProcess);
        let (node, _) = create_node("alloc-camera").unwrap();
        let names = ServiceNames::new(&prefix).unwrap();
        let mut publ = FramePublisher::new(&node, &names, FrameGeometry::rgb(W, H)).unwrap();
        let mut sent = 0;
        while !stop.load(Ordering::Relaxed) {
            publ.publish_with(|h, l, r| {
                h.capture_time_ns = gousm_ipc::monotonic_ns();
                l.fill(h.frame_id as u8);
                r.fill(h.frame_id as u8);
            })
            .unwrap();
            sent += 1;
            std::thread::sleep(Duration::from_millis(2));
        }
        sent
    })
}

/// The consumer process: drains the disparity service until `stop`, counting samples.
fn consumer(
    prefix: String,
    stop: Arc<AtomicBool>,
    got: Arc<AtomicU64>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        ROLE.set(Role::OtherProcess);
        let (node, _) = create_node("alloc-consumer").unwrap();
        let mut sub =
            DisparitySubscriber::new(&node, &ServiceNames::new(&prefix).unwrap()).unwrap();
        while !stop.load(Ordering::Relaxed) {
            if let gousm_ipc::Wait::Sample(_) = sub.wait_latest(Duration::from_millis(20)).unwrap()
            {
                got.fetch_add(1, Ordering::Relaxed);
            }
        }
    })
}

#[test]
fn steady_state_allocates_nothing_at_the_iceoryx2_ends() {
    let prefix = format!("gousmtest/{}/alloc-ipc", std::process::id());
    let f = FrameFormat {
        width: W as usize,
        height: H as usize,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let got = Arc::new(AtomicU64::new(0));
    let consumer = consumer(prefix.clone(), stop.clone(), got.clone());
    let (source, sink) = ipc_ends(
        &prefix,
        "alloc-source".into(),
        "alloc-sink".into(),
        WakeMode::Event,
        f,
    );
    let p = stub_pipeline::start(f, source, sink);
    let camera = camera(prefix, stop.clone());
    let (warm, measured) = (50u64, 300u64);
    let published = || p.counters().published;
    let wait = |n: u64| {
        let t = std::time::Instant::now();
        while published() < n && !p.stopping() {
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "pipeline stalled at {}",
                published()
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    wait(warm);
    let allocs = || {
        (
            PUBLISH_ALLOCS.load(Ordering::SeqCst),
            OTHER_ALLOCS.load(Ordering::SeqCst),
        )
    };
    let (a0, f0, g0) = (allocs(), published(), got.load(Ordering::SeqCst));
    wait(f0 + measured);
    let (a1, f1, g1) = (allocs(), published(), got.load(Ordering::SeqCst));
    stop.store(true, Ordering::SeqCst);
    let sent = camera.join().unwrap();
    consumer.join().unwrap();
    let r = p.stop();
    assert!(r.error.is_none(), "{:?}", r.error);
    // Every published frame came from the camera (it may have sent nothing after the window).
    assert!(
        sent >= f1,
        "the camera sent {sent} frames, {f1} were published"
    );
    assert!(g1 > g0, "the consumer received nothing in the window");
    assert!(
        a0.0 > 0 && a0.1 > 0,
        "the counting allocator counts nothing"
    );
    // Receive (iceoryx2 sample in, its rows converted into the slot's input), forward, post:
    // nothing.
    assert_eq!(
        a1.1 - a0.1,
        0,
        "{} allocations outside the publish stage over {} frames",
        a1.1 - a0.1,
        f1 - f0
    );
    // Publish: iceoryx2 0.10's `Publisher::loan_slice_uninit` heap-allocates the shared state
    // of each loaned sample (an `Rc`), one small allocation per frame that the runtime cannot
    // avoid through the crate's API; everything the runtime itself does there allocates
    // nothing. More than one per frame is ours.
    assert!(
        a1.0 - a0.0 <= f1 - f0,
        "{} allocations in the publish stage over {} frames (iceoryx2's loan accounts for one each)",
        a1.0 - a0.0,
        f1 - f0
    );
}
