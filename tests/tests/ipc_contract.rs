//! The wire contract of gousm-ipc as other processes (and other languages) see it: header field
//! offsets and sizes, service names and the disparity payload layout are pinned
//! here, so a change of layout fails a test instead of silently breaking a peer process.
//! Also a cross-crate round trip: a `gousm_model::DisparityMap` through the disparity service.

use std::mem::{offset_of, size_of};

use gousm_ipc::*;

/// The byte offsets of the named fields of `T`, in the order given.
macro_rules! offsets_of {
    ($t:ty: $($field:ident),+ $(,)?) => {
        [$(offset_of!($t, $field)),+]
    };
}

// Both headers are pinned field by field on purpose: each list is the wire layout a peer reads.
#[test]
fn frame_header_layout_is_pinned() {
    assert_eq!(size_of::<FrameHeader>(), 64);
    let offsets = offsets_of!(
        FrameHeader: magic, layout_version, frame_id, capture_time_ns, image_bytes, width, height,
        pixel_format, row_stride, focal_px, baseline_m, cx, cy
    );
    assert_eq!(offsets, [0, 4, 8, 16, 24, 32, 36, 40, 44, 48, 52, 56, 60]);
    assert_eq!(gousm_ipc::layout::FRAME_MAGIC.to_le_bytes(), *b"GSF1");
}

#[test]
fn disparity_header_layout_is_pinned() {
    assert_eq!(size_of::<DisparityHeader>(), 120);
    let offsets = offsets_of!(
        DisparityHeader: magic, layout_version, source_frame_id, capture_time_ns, stage_done_ns,
        anytime_stage, width, height, flags, focal_px, baseline_m, cx, cy
    );
    assert_eq!(
        offsets,
        [0, 4, 8, 16, 24, 88, 92, 96, 100, 104, 108, 112, 116]
    );
    assert_eq!(MAX_STAGE_STAMPS, 8);
    assert_eq!(
        (
            DISPARITY_HAS_DEPTH,
            DISPARITY_HAS_MASK,
            DISPARITY_HAS_CONFIDENCE
        ),
        (1, 2, 4)
    );
    // KITTI size: disparity 931500 B, mask at 931520 (64-aligned), confidence at 1397312,
    // depth at 1863104.
    let l = DisparityLayout::new(1242, 375, true);
    assert_eq!(
        (
            l.mask_offset,
            l.confidence_offset,
            l.depth_offset,
            l.payload_bytes
        ),
        (931_520, 1_397_312, Some(1_863_104), 1_863_104 + 4 * 465_750)
    );
}

#[test]
fn service_names_are_versioned_under_the_prefix() {
    let n = ServiceNames::new("car7").unwrap();
    assert_eq!(n.stereo.as_str(), "car7/gousm/v2/stereo");
    assert_eq!(n.disparity.as_str(), "car7/gousm/v2/disparity");
    assert_eq!(LAYOUT_VERSION, 2);
}

#[test]
fn a_model_disparity_map_crosses_the_disparity_service() {
    let (node, _) = create_node("tests-ipc-contract").unwrap();
    let names = ServiceNames::new(&format!("gousmtest/{}/contract", std::process::id())).unwrap();
    let mut sub = DisparitySubscriber::new(&node, &names).unwrap();
    let (w, h) = (12usize, 5usize);
    let mut map = gousm_model::DisparityMap::new(w, h);
    for (i, d) in map.data.iter_mut().enumerate() {
        *d = (i % 7) as f32 * 0.25; // exact in f16
    }
    let mask = gousm_model::Mask::filled(w, h, 1);
    let mut publ = DisparityPublisher::new(&node, &names, w as u32, h as u32, false).unwrap();
    let meta = DisparityMeta {
        source_frame_id: 9,
        ..Default::default()
    };
    publ.publish(&meta, &map.data, Some(&mask.data)).unwrap();
    let s = sub.receive_latest().unwrap().unwrap();
    let mut back = gousm_model::DisparityMap::new(w, h);
    s.disparity_into(&mut back.data).unwrap();
    assert_eq!(back, map);
    assert_eq!(s.mask(), &mask.data[..]);
    assert_eq!(s.depth(), None);
}
