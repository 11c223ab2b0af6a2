//! In-process tests of the typed API over real iceoryx2 shared memory (one process, one node).
//! Every test uses its own service prefix so tests can run in parallel.

use std::time::Duration;

use gousm_ipc::*;

fn names(test: &str) -> ServiceNames {
    ServiceNames::new(&format!("gousmtest/{}/{test}", std::process::id())).unwrap()
}

fn pattern(id: u64, left: &mut [u8], right: &mut [u8]) {
    for (i, b) in left.iter_mut().enumerate() {
        *b = (i as u64).wrapping_mul(31).wrapping_add(id) as u8;
    }
    for (i, b) in right.iter_mut().enumerate() {
        *b = (i as u64).wrapping_mul(17).wrapping_add(3 * id) as u8;
    }
}

/// This test's iceoryx2 node (`api-TEST`) and service names.
fn node_and_names(test: &str) -> (service::IpcNode, ServiceNames) {
    let (node, _) = create_node(&format!("api-{test}")).unwrap();
    (node, names(test))
}

/// Publishes a frame whose left image is all `left` and right image all `right`; its id.
fn fill_and_publish(publ: &mut FramePublisher, left: u8, right: u8) -> u64 {
    publ.publish_with(|_, l, r| {
        l.fill(left);
        r.fill(right);
    })
    .unwrap()
}

#[test]
fn frames_round_trip_in_place_with_checksums() {
    let (node, n) = node_and_names("roundtrip");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    let geometry = FrameGeometry::rgb(16, 8);
    let mut publ = FramePublisher::new(&node, &n, geometry).unwrap();
    assert_eq!(publ.subscriber_count(), 1);
    let mut expected = Vec::new();
    for _ in 0..5 {
        let id = publ
            .publish_with(|h, l, r| {
                h.capture_time_ns = 1000 + h.frame_id;
                pattern(h.frame_id, l, r);
            })
            .unwrap();
        let mut l = vec![0; geometry.image_bytes()];
        let mut r = vec![0; geometry.image_bytes()];
        pattern(id, &mut l, &mut r);
        expected.push((checksum(&l), checksum(&r)));
        let f = sub.receive_latest().unwrap().expect("frame");
        assert_eq!(f.frame_id(), id);
        assert_eq!(f.capture_time_ns(), 1000 + id);
        assert_eq!(f.geometry(), &geometry);
        assert_eq!(
            (checksum(f.left()), checksum(f.right())),
            expected[id as usize]
        );
        assert_eq!(f.left_row(1), &l[48..96]);
    }
    let s = sub.stats();
    assert_eq!((s.delivered, s.dropped(), s.rejected), (5, 0, 0));
    assert!(sub.receive_latest().unwrap().is_none());
}

#[test]
fn latest_wins_and_gaps_are_counted() {
    let (node, n) = node_and_names("latest");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    let mut publ = FramePublisher::new(&node, &n, FrameGeometry::rgb(4, 2)).unwrap();
    // 7 frames before the subscriber looks: the queue (2) keeps the newest two.
    for _ in 0..7 {
        fill_and_publish(&mut publ, 1, 2);
    }
    let f = sub.receive_latest().unwrap().unwrap();
    assert_eq!(f.frame_id(), 6);
    let s = sub.stats();
    // First frame seen is 5 (0..4 overwritten before the first receive: not gaps, since the
    // count starts at the first frame seen); 5 superseded by 6.
    assert_eq!(
        (s.first_seq, s.last_seq, s.superseded, s.lost),
        (Some(5), Some(6), 1, 0)
    );
    drop(f);
    // A gap inside the stream: frames 7..=9 overwritten, 10 and 11 queued.
    for _ in 0..5 {
        fill_and_publish(&mut publ, 0, 0);
    }
    let f = sub.receive_latest().unwrap().unwrap();
    assert_eq!(f.frame_id(), 11);
    let s = sub.stats();
    assert_eq!((s.delivered, s.superseded, s.lost), (2, 2, 3));
    // delivered + dropped accounts for every frame from the first seen to the last.
    assert_eq!(s.delivered + s.dropped(), 11 - 5 + 1);
}

#[test]
fn malformed_headers_are_rejected_counted_and_skipped() {
    let (node, n) = node_and_names("malformed");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    let mut publ = FramePublisher::new(&node, &n, FrameGeometry::rgb(4, 2)).unwrap();
    // Eleven kinds of malformed frame, as a camera outside the project might send them (one
    // built against layout version 1).
    type Fault = fn(&mut FrameHeader);
    let faults: [(Fault, RejectCause); 11] = [
        (|h| h.magic = 0xdead_beef, RejectCause::Magic),
        (|h| h.layout_version = 99, RejectCause::Version),
        (|h| h.layout_version = 1, RejectCause::Version),
        (|h| h.width += 1, RejectCause::Stride),
        (|h| h.pixel_format = 42, RejectCause::PixelFormat),
        (|h| h.image_bytes += 3, RejectCause::Size),
        (
            |h| {
                h.height += 1;
                h.image_bytes += h.row_stride as u64;
            },
            RejectCause::Truncated,
        ),
        (|h| h.focal_px = f32::NAN, RejectCause::Intrinsics),
        (|h| h.baseline_m = -0.54, RejectCause::Intrinsics),
        (|h| h.cx = 4.5, RejectCause::Intrinsics),
        (|h| h.cy = -1.0, RejectCause::Intrinsics),
    ];
    let mut expected = RejectCounts::default();
    for (k, (fault, cause)) in faults.iter().enumerate() {
        publ.publish_with(|h, l, r| {
            fault(h);
            l.fill(0);
            r.fill(0);
        })
        .unwrap();
        assert!(
            sub.receive_latest().unwrap().is_none(),
            "fault {k} accepted"
        );
        expected.add(*cause);
        assert_eq!(sub.stats().rejected, k as u64 + 1);
        assert_eq!(sub.stats().rejected_by, expected, "fault {k}");
    }
    fill_and_publish(&mut publ, 9, 9);
    let f = sub
        .receive_latest()
        .unwrap()
        .expect("valid frame after bad ones");
    assert_eq!(f.frame_id(), 11);
    // The rejected frames' ids are not counted as lost.
    assert_eq!(sub.stats().lost, 0);
    assert_eq!(f.left(), &[9u8; 24][..]);
}

#[test]
fn restarted_publisher_is_rejoined() {
    let (node, n) = node_and_names("restart");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    for round in 0..2 {
        let mut publ = FramePublisher::new(&node, &n, FrameGeometry::rgb(4, 2)).unwrap();
        for _ in 0..3 {
            fill_and_publish(&mut publ, round, round);
            let f = sub.receive_latest().unwrap().unwrap();
            assert_eq!(f.left()[0], round);
        }
    }
    let s = sub.stats();
    assert_eq!((s.delivered, s.restarts, s.dropped()), (6, 1, 0));
}

#[test]
fn disparity_f16_mask_confidence_and_depth_round_trip() {
    let (node, n) = node_and_names("disparity");
    let mut sub = DisparitySubscriber::new(&node, &n).unwrap();
    let (w, h) = (10u32, 3u32);
    let mut publ = DisparityPublisher::new(&node, &n, w, h, true).unwrap();
    assert_eq!(publ.layout().payload_bytes, 312);
    let disp: Vec<f32> = (0..30).map(|i| i as f32 * 1.5).collect();
    let mask: Vec<u8> = (0..30).map(|i| (i % 3 == 0) as u8).collect();
    let conf: Vec<u8> = (0..30).map(|i| 255 - 8 * i as u8).collect();
    let meta = DisparityMeta {
        source_frame_id: 41,
        capture_time_ns: 7,
        anytime_stage: 2,
        focal_px: 100.0,
        baseline_m: 0.5,
        cx: 4.5,
        cy: 1.0,
        ..Default::default()
    };
    let out = DisparityOutputs {
        disparity: &disp,
        mask: Some(&mask),
        confidence: Some(&conf),
    };
    publ.publish_outputs(&meta, &out).unwrap();
    let s = sub.receive_latest().unwrap().unwrap();
    let hd = s.header();
    assert_eq!(
        (hd.source_frame_id, hd.capture_time_ns, hd.anytime_stage),
        (41, 7, 2)
    );
    assert_eq!((hd.cx, hd.cy), (4.5, 1.0));
    assert_eq!(
        hd.flags,
        DISPARITY_HAS_DEPTH | DISPARITY_HAS_MASK | DISPARITY_HAS_CONFIDENCE
    );
    // in place, at the offset the layout documents
    assert_eq!(s.layout().confidence_offset, 128);
    assert_eq!(s.confidence(), Some(&conf[..]));
    assert_eq!(&s.payload()[128..158], &conf[..]);
    assert!(hd.stage_done_ns[stage::PUBLISHED] > 0);
    let mut back = vec![0f32; 30];
    s.disparity_into(&mut back).unwrap();
    // Multiples of 1.5 up to 43.5 are exact in f16.
    assert_eq!(back, disp);
    assert_eq!(s.disparity_bits()[1], half::f16::from_f32(1.5).to_bits());
    assert_eq!(s.mask(), &mask[..]);
    let depth = s.depth().unwrap();
    assert_eq!(depth[0], 0.0);
    assert_eq!(depth[2], 50.0 / 3.0);
    drop(s);
    assert!(publ.publish(&meta, &disp[..29], None).is_err());
    let short = DisparityOutputs {
        confidence: Some(&conf[..29]),
        ..out
    };
    assert!(publ.publish_outputs(&meta, &short).is_err());
    // Without a confidence the section is zero and the sample says there is none.
    publ.publish(&meta, &disp, Some(&mask)).unwrap();
    let s = sub.receive_latest().unwrap().unwrap();
    assert_eq!(s.header().flags & DISPARITY_HAS_CONFIDENCE, 0);
    assert_eq!(s.confidence(), None);
    assert!(s.payload()[128..158].iter().all(|&b| b == 0));
}

#[test]
fn disparity_of_an_old_layout_is_rejected_and_counted() {
    let (node, _) = create_node("api-disparity-v1").unwrap();
    let n = names("disparity-v1");
    let mut sub = DisparitySubscriber::new(&node, &n).unwrap();
    let mut publ = DisparityPublisher::new(&node, &n, 10, 3, false).unwrap();
    let meta = DisparityMeta {
        source_frame_id: 1,
        ..Default::default()
    };
    // A publisher built against layout version 1, and one that truncates the confidence away.
    type Fault = fn(&mut DisparityHeader);
    let faults: [(Fault, RejectCause); 3] = [
        (|h| h.layout_version = 1, RejectCause::Version),
        (|h| h.magic = 0, RejectCause::Magic),
        (|h| h.height += 1, RejectCause::Truncated),
    ];
    let mut expected = RejectCounts::default();
    for (k, (fault, cause)) in faults.iter().enumerate() {
        let mut loaned = publ.loan(&meta).unwrap();
        fault(loaned.header_mut());
        loaned.publish().unwrap();
        assert!(
            sub.receive_latest().unwrap().is_none(),
            "fault {k} accepted"
        );
        expected.add(*cause);
        assert_eq!(sub.stats().rejected_by, expected, "fault {k}");
    }
    assert_eq!(sub.stats().rejected_by.get(RejectCause::Version), 1);
    let disp = [2.0f32; 30];
    publ.publish(&meta, &disp, None).unwrap();
    let s = sub
        .receive_latest()
        .unwrap()
        .expect("a valid sample after bad ones");
    assert_eq!(s.header().layout_version, LAYOUT_VERSION);
}

#[test]
fn event_wait_times_out_and_watchdog_reports_missing_publisher() {
    let (node, n) = node_and_names("watchdog");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    sub.set_watchdog(Duration::from_millis(30));
    // A short wait times out; on a loaded machine the 30 ms may already have passed since the
    // subscriber was made, and then this first wait is the watchdog's report.
    let mut missing = match sub.wait_latest(Duration::from_millis(1)).unwrap() {
        Wait::Timeout => 0,
        Wait::Missing { since_last } => {
            assert!(since_last >= Duration::from_millis(30));
            1
        }
        Wait::Sample(_) => panic!("a frame without a publisher"),
    };
    // Keep waiting: the watchdog fires once per outage.
    for _ in 0..100 {
        if let Wait::Missing { since_last } = sub.wait_latest(Duration::from_millis(20)).unwrap() {
            assert!(since_last >= Duration::from_millis(30));
            missing += 1;
        }
        if missing > 0 && sub.since_last_frame() > Duration::from_millis(80) {
            break;
        }
    }
    assert_eq!(missing, 1);
    assert_eq!(sub.stats().watchdog_reports, 1);
    let mut publ = FramePublisher::new(&node, &n, FrameGeometry::rgb(4, 2)).unwrap();
    fill_and_publish(&mut publ, 1, 1);
    for mode in [WakeMode::Event, WakeMode::BusyPoll] {
        sub.set_wake_mode(mode);
        fill_and_publish(&mut publ, 2, 2);
        match sub.wait_latest(Duration::from_secs(5)).unwrap() {
            Wait::Sample(f) => assert_eq!(f.left()[0], 2),
            other => panic!("expected a frame, got {other:?}"),
        }
    }
}

#[test]
fn waitset_loop_delivers_and_stops() {
    let (node, n) = node_and_names("waitset");
    let mut sub = DisparitySubscriber::new(&node, &n).unwrap();
    let mut publ = DisparityPublisher::new(&node, &n, 2, 2, false).unwrap();
    let meta = DisparityMeta::default();
    publ.publish(&meta, &[1.0, 2.0, 3.0, 4.0], None).unwrap();
    let mut got = None;
    sub.run_waitset(Duration::from_millis(10), |w, _| match w {
        Wait::Sample(s) => {
            got = Some(s.disparity_bits().to_vec());
            false
        }
        _ => true,
    })
    .unwrap();
    let bits: Vec<u16> = [1.0f32, 2.0, 3.0, 4.0]
        .iter()
        .map(|&x| half::f16::from_f32(x).to_bits())
        .collect();
    assert_eq!(got, Some(bits));
}

#[test]
fn holding_a_frame_while_draining_still_yields_the_newest() {
    let (node, n) = node_and_names("holding");
    let mut sub = FrameSubscriber::new(&node, &n).unwrap();
    let mut publ = FramePublisher::new(&node, &n, FrameGeometry::rgb(4, 2)).unwrap();
    let send = |p: &mut FramePublisher| fill_and_publish(p, 0, 0);
    send(&mut publ);
    let held = sub.receive_latest().unwrap().unwrap(); // one borrow held by the caller
    send(&mut publ);
    send(&mut publ);
    // Draining needs a second borrow for the candidate and a third for the next: the older
    // candidate is released so the newest frame still wins.
    let f = sub.receive_latest().unwrap().unwrap();
    assert_eq!((held.frame_id(), f.frame_id()), (0, 2));
    let s = sub.stats();
    assert_eq!((s.delivered, s.superseded, s.lost), (2, 1, 0));
}
