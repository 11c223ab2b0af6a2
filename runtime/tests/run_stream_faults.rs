//! `gousm run` as a separate process fed by a camera written here (this test process, a
//! `FramePublisher`), which sends what a camera outside the project might: malformed frames of
//! every kind among valid ones. The runtime rejects each at the IPC boundary, names its cause in
//! its log, counts it by cause in its summary and its stats JSON, and publishes only the valid
//! frames, none of whose ids are counted as lost. And a camera that changes its frame size
//! mid-stream: the runtime follows it (buffers, calibration, disparity publisher of the new size)
//! and says so in its log; every sample carries the stub's confidence, lowered where the mask
//! says, and the camera's principal point.

use std::time::{Duration, Instant};

use gousm_ipc::{
    DisparitySubscriber, FrameGeometry, FrameHeader, FramePublisher, ServiceNames, Wait,
    create_node,
};
use gousm_runtime::model::StubModel;

mod gousm_run;
use gousm_run::{Run, stub_confidence, until_running};

type Fault = fn(&mut FrameHeader);

/// The stub's confidence ramp in every pixel of a sample, halved (the default occlusion factor)
/// where the sample's mask is set, in 8 bits; the principal point the camera sent.
fn check_confidence(d: &gousm_ipc::DisparitySample) {
    let (w, h) = (d.width(), d.height());
    let id = d.header().source_frame_id;
    assert_eq!(
        (d.header().cx, d.header().cy),
        (w as f32 / 2.0, h as f32 / 2.0)
    );
    let conf = d
        .confidence()
        .unwrap_or_else(|| panic!("frame {id}: no confidence"));
    for (i, (&c, &m)) in conf.iter().zip(d.mask()).enumerate() {
        let want = stub_confidence(i % w, w, m != 0);
        assert_eq!(c, want, "frame {id}: confidence at pixel {i}");
    }
}

#[test]
fn malformed_frames_are_rejected_by_cause_and_not_counted_as_lost() {
    let run = Run::start("rejects");
    let names = ServiceNames::new(&run.prefix).unwrap();
    let (node, _) = create_node(&format!("rejects-camera-{}", std::process::id())).unwrap();
    let mut cam = FramePublisher::new(&node, &names, FrameGeometry::rgb(64, 32)).unwrap();
    let mut out = DisparitySubscriber::new(&node, &names).unwrap();
    let warmup = until_running(&mut cam, &mut out);
    // (cause name in the counters, fault), two frames of each: the second one of a cause inside
    // the log's interval is counted but not logged.
    let faults: [(&str, Fault); 10] = [
        ("magic", |h| h.magic ^= 1),
        ("version", |h| h.layout_version = 7),
        ("size", |h| h.image_bytes -= 1),
        ("stride", |h| h.row_stride = 3),
        ("pixel_format", |h| h.pixel_format = 9),
        ("truncated", |h| {
            h.height *= 2;
            h.image_bytes *= 2;
        }),
        ("intrinsics", |h| h.focal_px = f32::NAN),
        ("intrinsics", |h| h.baseline_m = -0.54),
        ("intrinsics", |h| h.cx = 65.0),
        ("intrinsics", |h| h.cy = f32::INFINITY),
    ];
    let period = Duration::from_millis(15);
    let mut sent = warmup;
    let mut send = |fault: Option<Fault>| {
        cam.publish_with(|h, l, r| {
            // the stub model reads the red byte of pixel 0
            l[0] = (h.frame_id % 256) as u8;
            r[0] = 1;
            if let Some(f) = fault {
                f(h);
            }
        })
        .unwrap();
        sent += 1;
        std::thread::sleep(period);
    };
    for _ in 0..5 {
        send(None);
    }
    for (_, fault) in faults {
        send(Some(fault));
        send(None);
        send(Some(fault));
    }
    for _ in 0..5 {
        send(None);
    }
    std::thread::sleep(Duration::from_millis(300));
    let (stats, stdout, stderr) = run.finish();

    let c = &stats["counters"];
    let r = &c["rejected"];
    for (cause, want) in [
        ("magic", 2),
        ("version", 2),
        ("size", 2),
        ("stride", 2),
        ("pixel_format", 2),
        ("truncated", 2),
        ("intrinsics", 8),
    ] {
        assert_eq!(r[cause], want, "{cause}: {r}");
        assert!(
            stderr
                .lines()
                .any(|l| l.contains("rejected malformed sample")
                    && l.contains(&format!("({cause})"))),
            "no log line names {cause}: {stderr}"
        );
    }
    // The summary says the same.
    assert!(
        stdout.contains(
            "rejected malformed: 20 (magic 2, version 2, size 2, stride 2, pixel_format 2, \
             truncated 2, intrinsics 8)"
        ),
        "{stdout}"
    );
    let g = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("{k}: {c}"));
    assert_eq!(g("lost_upstream"), 0, "{c}");
    assert_eq!(g("dropped_error"), 0, "{c}");
    // Every frame sent from the first one the runtime saw is received, skipped or rejected.
    let seen = g("received") + g("skipped_at_source") + g("wrong_size") + 20;
    assert_eq!(sent - g("first_frame_id"), seen, "{c}");
    assert_eq!(
        g("received"),
        g("published") + g("dropped_superseded"),
        "{c}"
    );
}

#[test]
fn a_camera_that_changes_resolution_mid_stream_is_followed() {
    let run = Run::start("resize");
    let names = ServiceNames::new(&run.prefix).unwrap();
    let (node, _) = create_node(&format!("resize-camera-{}", std::process::id())).unwrap();
    let mut out = DisparitySubscriber::new(&node, &names).unwrap();
    let (small, large) = ((64u32, 32u32), (96u32, 48u32));
    let mut cam = FramePublisher::new(&node, &names, FrameGeometry::rgb(small.0, small.1)).unwrap();
    let mut sent = until_running(&mut cam, &mut out);
    let period = Duration::from_millis(20);
    // Every disparity sample the consumer sees: (frame id, width, height, value at a pixel).
    let mut seen: Vec<(u64, usize, usize, f32)> = Vec::new();
    let pump = |out: &mut DisparitySubscriber, seen: &mut Vec<(u64, usize, usize, f32)>| {
        let t = Instant::now();
        while t.elapsed() < period {
            if let Wait::Sample(d) = out.wait_latest(Duration::from_millis(5)).unwrap() {
                let v = d.disparity_f16()[d.width() + 3].to_f32();
                seen.push((d.header().source_frame_id, d.width(), d.height(), v));
                check_confidence(&d);
            }
        }
    };
    let send = |cam: &mut FramePublisher| {
        cam.publish_with(|h, l, r| {
            l[0] = (h.frame_id % 256) as u8;
            r[0] = 1;
        })
        .unwrap()
    };
    for _ in 0..20 {
        send(&mut cam);
        sent += 1;
        pump(&mut out, &mut seen);
    }
    // The camera switches to a larger size: a new publisher (a new payload size), numbering on.
    let next_id = cam.next_frame_id();
    drop(cam);
    let mut cam = FramePublisher::new(&node, &names, FrameGeometry::rgb(large.0, large.1)).unwrap();
    cam.set_next_frame_id(next_id);
    let first_large = next_id;
    for _ in 0..40 {
        send(&mut cam);
        sent += 1;
        pump(&mut out, &mut seen);
    }
    for _ in 0..10 {
        pump(&mut out, &mut seen);
    }
    let (stats, _stdout, stderr) = run.finish();
    let c = &stats["counters"];
    let g = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("{k}: {c}"));
    assert_eq!(g("resolution_changes"), 1, "{c}");
    assert_eq!(g("wrong_size"), 0, "{c}");
    assert_eq!(g("dropped_error"), 0, "{c}");
    assert!(
        stderr.contains("changed size from 64x32 to 96x48"),
        "no log of the change: {stderr}"
    );
    assert!(
        stderr.contains("forward reconfigured for 96x48"),
        "no log of the recalibration: {stderr}"
    );
    // Every output has the size of its input frame and the stub's value for that frame.
    for &(id, w, h, v) in &seen {
        let want = if id < first_large { small } else { large };
        assert_eq!((w, h), (want.0 as usize, want.1 as usize), "frame {id}");
        assert_eq!(v, StubModel::disparity_for((id % 256) as u8), "frame {id}");
    }
    assert!(
        seen.iter().filter(|s| s.0 >= first_large).count() >= 30,
        "too few outputs after the change: {seen:?}"
    );
    // Frames sent after the runtime came up: all accounted; at most the frames in flight at
    // the change (the pipeline's 5 slots) dropped.
    let received = g("received");
    let dropped = g("skipped_at_source") + g("lost_upstream") + g("dropped_superseded");
    assert_eq!(
        sent - g("first_frame_id"),
        received + g("skipped_at_source") + g("lost_upstream"),
        "{c}"
    );
    assert!(
        dropped <= 6,
        "{dropped} frames dropped around the change: {c}"
    );
}
