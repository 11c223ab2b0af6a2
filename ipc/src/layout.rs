//! Wire layouts shared by every process: the stereo-frame header, the disparity header, and the
//! byte layout of both payloads. One definition, used by the camera, the runtime and the sinks.
//!
//! Both headers are `#[repr(C)]`, contain only fixed-size integers and floats (no padding holes:
//! every field is 4 or 8 bytes wide and the 8-byte fields come first), and derive `ZeroCopySend`
//! with a fixed `#[type_name]` so that separately built binaries agree on the type identity. The
//! `magic` and `layout_version` fields are checked by the subscribers on every sample; a change
//! of layout bumps [`LAYOUT_VERSION`], which the service names carry (`gousm/v2/...`). A type
//! name's own `::vN` is the version of that header struct: the frame header is unchanged since
//! layout 1 and keeps `::v1`, the disparity header is `::v2`.
//!
//! # Stereo frame payload (`[u8]`)
//! ```text
//! offset 0                : left image,  height rows of row_stride bytes (row_stride >= width * bpp)
//! offset image_bytes      : right image, same layout
//! image_bytes = row_stride * height, payload length = 2 * image_bytes rounded up to 64
//! ```
//! Pixels are interleaved 8-bit (`Rgb8`: R,G,B; `Gray8`: one byte). The payload starts on a
//! [`PAYLOAD_ALIGNMENT`]-byte boundary.
//!
//! # Disparity payload (`[u8]`)
//! With `n = width * height` and `align(x) = x rounded up to a multiple of 64`:
//! ```text
//! offset 0                            : disparity, n x u16 = IEEE half-float bits (half::f16), little
//!                                       endian, left-view pixels, 0 = no value
//! offset mask = align(2n)             : occlusion mask, n x u8, 1 = occluded or left-exclusive,
//!                                       0 = visible (all 0 unless flags has DISPARITY_HAS_MASK)
//! offset confidence = align(mask + n) : confidence, n x u8, round(255 c) for c in [0, 1],
//!                                       255 = most confident, 0 = no confidence
//!                                       (all 0 unless flags has DISPARITY_HAS_CONFIDENCE)
//! offset depth = align(confidence + n): only when flags has DISPARITY_HAS_DEPTH: n x f32 metres,
//!                                       depth = focal_px * baseline_m / disparity, 0 = no value
//! payload length = confidence + n (no depth) or depth + 4n (with depth), rounded up to 64
//! ```
//! The payload starts on a 64-byte boundary, so every section is aligned for its element type
//! (and for SIMD loads). Consumers read the sections in place (see `DisparitySample`).
//!
//! The confidence section is always there, like the mask: a consumer finds every u8 section at
//! an offset that depends on the size alone, and only the optional f32 depth moves nothing
//! before it. A publisher that computes no confidence leaves it zero (no pixel is trusted) and
//! the flag clear.
//!
//! Layout version 2 added the confidence section and the principal point (`cx`, `cy`) in the
//! header; version 1 subscribers and publishers never meet version 2 ones (the version is in the
//! service names), and a version-1 header on a version-2 service is rejected as
//! [`Malformed::Version`].

use iceoryx2::prelude::*;

/// `b"GSF1"` read as a little-endian u32: marks a stereo-frame header.
pub const FRAME_MAGIC: u32 = u32::from_le_bytes(*b"GSF1");
/// `b"GSD1"` read as a little-endian u32: marks a disparity header.
pub const DISPARITY_MAGIC: u32 = u32::from_le_bytes(*b"GSD1");
/// Version of both layouts in this file; the service names carry it (`gousm/v2/...`, see
/// `ServiceNames`), so a bump keeps processes of different versions apart.
pub const LAYOUT_VERSION: u32 = 2;
/// Alignment of every payload (bytes); sections inside the disparity payload are aligned to it.
/// Payloads are slices of [`Bytes64`], so their length is the layout's length rounded up to a
/// multiple of 64 (the tail is padding).
pub const PAYLOAD_ALIGNMENT: usize = 64;

/// The payload element of both services: 64 plain bytes, 64-byte aligned. (iceoryx2 pads every
/// slice element to the payload alignment, so a `[u8]` payload aligned to 64 would take 64 bytes
/// per byte; 64-byte blocks give the alignment without the waste.)
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[repr(align(64))]
#[type_name("gousm::Bytes64")]
pub struct Bytes64(pub [u8; 64]);

/// Number of [`Bytes64`] blocks that hold `bytes` bytes.
pub fn blocks_for(bytes: usize) -> usize {
    bytes.div_ceil(PAYLOAD_ALIGNMENT)
}

/// The blocks as bytes.
pub fn as_bytes(blocks: &[Bytes64]) -> &[u8] {
    // SAFETY: Bytes64 is repr(C) [u8; 64] (size 64, no padding); any byte is a valid u8.
    unsafe { std::slice::from_raw_parts(blocks.as_ptr().cast::<u8>(), blocks.len() * 64) }
}

/// The blocks as mutable bytes.
pub fn as_bytes_mut(blocks: &mut [Bytes64]) -> &mut [u8] {
    // SAFETY: as in `as_bytes`; the borrow is exclusive.
    unsafe { std::slice::from_raw_parts_mut(blocks.as_mut_ptr().cast::<u8>(), blocks.len() * 64) }
}
/// Number of per-stage timestamps a disparity header carries.
pub const MAX_STAGE_STAMPS: usize = 8;

/// Indices into [`DisparityHeader::stage_done_ns`] used by the runtime (a convention, not
/// enforced; unused entries are 0).
pub mod stage {
    /// The frame was taken from the stereo-frame service.
    pub const RECEIVED: usize = 0;
    /// The frame is in the network's input format (the runtime converts while receiving, so
    /// this equals [`RECEIVED`]).
    pub const PREPROCESSED: usize = 1;
    /// The network's forward pass (up to the anytime stage used) finished.
    pub const FORWARD: usize = 2;
    /// Occlusion mask and GOAPP finished.
    pub const POSTPROCESSED: usize = 3;
    /// The disparity sample was handed to iceoryx2 (stamped by `DisparityPublisher`).
    pub const PUBLISHED: usize = 4;
}

/// Flag in [`DisparityHeader::flags`]: the payload has the depth section.
pub const DISPARITY_HAS_DEPTH: u32 = 1;
/// Flag in [`DisparityHeader::flags`]: the occlusion mask section holds a computed mask (when
/// clear, the mask section exists but is all zero).
pub const DISPARITY_HAS_MASK: u32 = 2;
/// Flag in [`DisparityHeader::flags`]: the confidence section holds a computed confidence (when
/// clear, the section exists but is all zero).
pub const DISPARITY_HAS_CONFIDENCE: u32 = 4;

/// Pixel formats of the stereo-frame payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit interleaved R, G, B.
    Rgb8 = 1,
    /// 8-bit grey.
    Gray8 = 2,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Gray8 => 1,
        }
    }
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(PixelFormat::Rgb8),
            2 => Some(PixelFormat::Gray8),
            _ => None,
        }
    }
}

/// User header of every stereo-frame sample. All times are CLOCK_MONOTONIC nanoseconds
/// ([`crate::monotonic_ns`]), comparable across processes on one machine.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gousm::StereoFrameHeader::v1")]
pub struct FrameHeader {
    /// [`FRAME_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Consecutive per camera run, starting at the camera's start id (0 by default). Gaps seen by
    /// a subscriber are frames it lost (latest frame wins).
    pub frame_id: u64,
    /// When the frame was captured (CLOCK_MONOTONIC ns).
    pub capture_time_ns: u64,
    /// Bytes of one image: `row_stride * height`. The payload holds `2 * image_bytes`.
    pub image_bytes: u64,
    pub width: u32,
    pub height: u32,
    /// [`PixelFormat`] as u32.
    pub pixel_format: u32,
    /// Bytes from one row to the next (`>= width * bytes_per_pixel`).
    pub row_stride: u32,
    /// Focal length in pixels (rectified pair).
    pub focal_px: f32,
    /// Stereo baseline in metres.
    pub baseline_m: f32,
    /// Principal point x (pixels).
    pub cx: f32,
    /// Principal point y (pixels).
    pub cy: f32,
}

/// Frame geometry and intrinsics, the part of [`FrameHeader`] fixed per camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameGeometry {
    pub width: u32,
    pub height: u32,
    pub pixel_format: PixelFormat,
    pub row_stride: u32,
    pub focal_px: f32,
    pub baseline_m: f32,
    pub cx: f32,
    pub cy: f32,
}

impl FrameGeometry {
    /// RGB8, tightly packed rows, KITTI-like intrinsics (focal 721.5 px, baseline 0.54 m,
    /// principal point at the image centre). Override the public fields as needed.
    pub fn rgb(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            pixel_format: PixelFormat::Rgb8,
            row_stride: width * 3,
            focal_px: 721.5,
            baseline_m: 0.54,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }

    /// Bytes of one image (`row_stride * height`).
    pub fn image_bytes(&self) -> usize {
        self.row_stride as usize * self.height as usize
    }

    /// Bytes of the whole payload (left then right image).
    pub fn payload_bytes(&self) -> usize {
        2 * self.image_bytes()
    }

    /// A header with every field set from this geometry, frame id and capture time.
    pub fn header(&self, frame_id: u64, capture_time_ns: u64) -> FrameHeader {
        FrameHeader {
            magic: FRAME_MAGIC,
            layout_version: LAYOUT_VERSION,
            frame_id,
            capture_time_ns,
            image_bytes: self.image_bytes() as u64,
            width: self.width,
            height: self.height,
            pixel_format: self.pixel_format as u32,
            row_stride: self.row_stride,
            focal_px: self.focal_px,
            baseline_m: self.baseline_m,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// Checks the geometry itself: non-zero sizes, a stride that holds a row, and intrinsics
    /// depth can be computed from (see [`FrameGeometry::check_intrinsics`]).
    pub fn check(&self) -> Result<(), Malformed> {
        self.check_shape()?;
        self.check_intrinsics()
    }

    /// Non-zero sizes and a stride that holds a row.
    pub fn check_shape(&self) -> Result<(), Malformed> {
        if self.width == 0 || self.height == 0 {
            return Err(Malformed::Size(format!(
                "zero-sized frame {}x{}",
                self.width, self.height
            )));
        }
        let min_stride = self.width as u64 * self.pixel_format.bytes_per_pixel() as u64;
        if (self.row_stride as u64) < min_stride {
            return Err(Malformed::Stride(format!(
                "row stride {} < width {} x {} bytes",
                self.row_stride,
                self.width,
                self.pixel_format.bytes_per_pixel()
            )));
        }
        Ok(())
    }

    /// Focal length and baseline finite and positive (depth is `focal * baseline / disparity`:
    /// a NaN or a negative value would be published as depth), principal point finite and inside
    /// the image (`0 <= cx <= width`, `0 <= cy <= height`, pixel-edge coordinates).
    pub fn check_intrinsics(&self) -> Result<(), Malformed> {
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !positive(self.focal_px) {
            return Err(Malformed::Intrinsics(format!(
                "focal length {} px (must be finite and > 0)",
                self.focal_px
            )));
        }
        if !positive(self.baseline_m) {
            return Err(Malformed::Intrinsics(format!(
                "baseline {} m (must be finite and > 0)",
                self.baseline_m
            )));
        }
        let inside = |v: f32, max: u32| v.is_finite() && (0.0..=max as f32).contains(&v);
        if !inside(self.cx, self.width) || !inside(self.cy, self.height) {
            return Err(Malformed::Intrinsics(format!(
                "principal point ({}, {}) outside the {}x{} image",
                self.cx, self.cy, self.width, self.height
            )));
        }
        Ok(())
    }
}

/// Why a received header was rejected.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Malformed {
    #[error("bad magic {0:#010x}")]
    Magic(u32),
    #[error("layout version {0}, expected {LAYOUT_VERSION}")]
    Version(u32),
    #[error("unknown pixel format {0}")]
    PixelFormat(u32),
    /// Zero width or height, or `image_bytes` not `row_stride * height`.
    #[error("{0}")]
    Size(String),
    /// A row stride shorter than a row.
    #[error("{0}")]
    Stride(String),
    /// The payload is not as long as the header says (truncated or oversized sample).
    #[error("{0}")]
    Truncated(String),
    /// Focal length, baseline or principal point unusable.
    #[error("intrinsics: {0}")]
    Intrinsics(String),
}

/// The cause of a rejection, without its details: what the rejection counters are kept by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RejectCause {
    Magic = 0,
    Version = 1,
    Size = 2,
    Stride = 3,
    PixelFormat = 4,
    Truncated = 5,
    Intrinsics = 6,
}

impl RejectCause {
    /// Every cause, in counter order.
    pub const ALL: [RejectCause; 7] = [
        RejectCause::Magic,
        RejectCause::Version,
        RejectCause::Size,
        RejectCause::Stride,
        RejectCause::PixelFormat,
        RejectCause::Truncated,
        RejectCause::Intrinsics,
    ];

    /// Short name used in logs, summaries and JSON keys.
    pub fn name(self) -> &'static str {
        match self {
            RejectCause::Magic => "magic",
            RejectCause::Version => "version",
            RejectCause::Size => "size",
            RejectCause::Stride => "stride",
            RejectCause::PixelFormat => "pixel_format",
            RejectCause::Truncated => "truncated",
            RejectCause::Intrinsics => "intrinsics",
        }
    }
}

impl Malformed {
    pub fn cause(&self) -> RejectCause {
        match self {
            Malformed::Magic(_) => RejectCause::Magic,
            Malformed::Version(_) => RejectCause::Version,
            Malformed::PixelFormat(_) => RejectCause::PixelFormat,
            Malformed::Size(_) => RejectCause::Size,
            Malformed::Stride(_) => RejectCause::Stride,
            Malformed::Truncated(_) => RejectCause::Truncated,
            Malformed::Intrinsics(_) => RejectCause::Intrinsics,
        }
    }
}

/// Rejected samples counted by [`RejectCause`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RejectCounts(pub [u64; RejectCause::ALL.len()]);

impl RejectCounts {
    pub fn get(&self, cause: RejectCause) -> u64 {
        self.0[cause as usize]
    }
    pub fn add(&mut self, cause: RejectCause) {
        self.0[cause as usize] += 1;
    }
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }
    /// `(cause, count)` for every cause, in counter order (zeros included).
    pub fn iter(&self) -> impl Iterator<Item = (RejectCause, u64)> + '_ {
        RejectCause::ALL.iter().map(|&c| (c, self.get(c)))
    }
    /// Counts minus an earlier snapshot of the same counters (saturating).
    pub fn since(&self, earlier: &RejectCounts) -> RejectCounts {
        let mut d = *self;
        for (v, e) in d.0.iter_mut().zip(earlier.0) {
            *v = v.saturating_sub(e);
        }
        d
    }
}

impl std::fmt::Display for RejectCounts {
    /// `magic 1, intrinsics 2` (non-zero causes only; `none` when there are none).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut first = true;
        for (c, n) in self.iter().filter(|&(_, n)| n > 0) {
            write!(f, "{}{} {n}", if first { "" } else { ", " }, c.name())?;
            first = false;
        }
        if first {
            f.write_str("none")?;
        }
        Ok(())
    }
}

/// The first two checks of both headers: the service's magic, then this crate's layout version.
fn check_magic_version(magic: u32, expected: u32, version: u32) -> Result<(), Malformed> {
    if magic != expected {
        return Err(Malformed::Magic(magic));
    }
    if version != LAYOUT_VERSION {
        return Err(Malformed::Version(version));
    }
    Ok(())
}

impl FrameHeader {
    /// Checks, in this order, magic, version, pixel format, sizes and stride, that the payload is
    /// `payload_len` bytes long as the header says, and the intrinsics. Returns the geometry on
    /// success; the error's [`Malformed::cause`] names the first check that failed.
    pub fn validate(&self, payload_len: usize) -> Result<FrameGeometry, Malformed> {
        check_magic_version(self.magic, FRAME_MAGIC, self.layout_version)?;
        let pixel_format = PixelFormat::from_u32(self.pixel_format)
            .ok_or(Malformed::PixelFormat(self.pixel_format))?;
        let geometry = FrameGeometry {
            width: self.width,
            height: self.height,
            pixel_format,
            row_stride: self.row_stride,
            focal_px: self.focal_px,
            baseline_m: self.baseline_m,
            cx: self.cx,
            cy: self.cy,
        };
        geometry.check_shape()?;
        let image_bytes = self.row_stride as u64 * self.height as u64;
        if self.image_bytes != image_bytes {
            return Err(Malformed::Size(format!(
                "image_bytes {} != row_stride {} x height {}",
                self.image_bytes, self.row_stride, self.height
            )));
        }
        if blocks_for(2 * image_bytes as usize) * PAYLOAD_ALIGNMENT != payload_len {
            return Err(Malformed::Truncated(format!(
                "payload {} bytes, header says 2 x {} ({}x{}) rounded up to 64",
                payload_len, image_bytes, self.width, self.height
            )));
        }
        geometry.check_intrinsics()?;
        Ok(geometry)
    }
}

/// User header of every disparity sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("gousm::DisparityHeader::v2")]
pub struct DisparityHeader {
    /// [`DISPARITY_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// `frame_id` of the stereo frame this disparity was computed from.
    pub source_frame_id: u64,
    /// `capture_time_ns` of that frame (CLOCK_MONOTONIC ns).
    pub capture_time_ns: u64,
    /// CLOCK_MONOTONIC ns at which each processing stage finished (indices in [`stage`]);
    /// 0 = not stamped.
    pub stage_done_ns: [u64; MAX_STAGE_STAMPS],
    /// Index of the anytime stage whose output this is (0: 1/8 ... 3: full resolution).
    pub anytime_stage: u32,
    pub width: u32,
    pub height: u32,
    /// Bit set of `DISPARITY_HAS_*`.
    pub flags: u32,
    pub focal_px: f32,
    pub baseline_m: f32,
    /// Principal point x of the left view (pixels, as in [`FrameHeader::cx`]).
    pub cx: f32,
    /// Principal point y (pixels).
    pub cy: f32,
}

/// Byte offsets of the sections of a disparity payload (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DisparityLayout {
    pub pixels: usize,
    pub disparity_offset: usize,
    pub mask_offset: usize,
    pub confidence_offset: usize,
    pub depth_offset: Option<usize>,
    pub payload_bytes: usize,
}

fn align_up(x: usize) -> usize {
    x.div_ceil(PAYLOAD_ALIGNMENT) * PAYLOAD_ALIGNMENT
}

impl DisparityLayout {
    pub fn new(width: u32, height: u32, with_depth: bool) -> Self {
        let n = width as usize * height as usize;
        let mask_offset = align_up(2 * n);
        let confidence_offset = align_up(mask_offset + n);
        let (depth_offset, payload_bytes) = if with_depth {
            let d = align_up(confidence_offset + n);
            (Some(d), d + 4 * n)
        } else {
            (None, confidence_offset + n)
        };
        Self {
            pixels: n,
            disparity_offset: 0,
            mask_offset,
            confidence_offset,
            depth_offset,
            payload_bytes,
        }
    }
}

impl DisparityHeader {
    /// Checks magic, version and that the sizes match a payload of `payload_len` bytes.
    pub fn validate(&self, payload_len: usize) -> Result<DisparityLayout, Malformed> {
        check_magic_version(self.magic, DISPARITY_MAGIC, self.layout_version)?;
        if self.width == 0 || self.height == 0 {
            return Err(Malformed::Size(format!(
                "zero-sized disparity {}x{}",
                self.width, self.height
            )));
        }
        let layout = DisparityLayout::new(
            self.width,
            self.height,
            self.flags & DISPARITY_HAS_DEPTH != 0,
        );
        if blocks_for(layout.payload_bytes) * PAYLOAD_ALIGNMENT != payload_len {
            return Err(Malformed::Truncated(format!(
                "payload {} bytes, header {}x{} (flags {:#x}) needs {}",
                payload_len, self.width, self.height, self.flags, layout.payload_bytes
            )));
        }
        Ok(layout)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_sizes_have_no_padding() {
        // 4+4 + 8+8+8 + 4*4 + 4*4 = 64: every field accounted for, no padding.
        assert_eq!(std::mem::size_of::<FrameHeader>(), 64);
        // 4+4 + 8+8 + 8*8 + 4*4 + 4*4 = 120.
        assert_eq!(std::mem::size_of::<DisparityHeader>(), 120);
        assert_eq!(std::mem::align_of::<DisparityHeader>(), 8);
    }

    #[test]
    fn disparity_layout_by_hand() {
        // 10x3: n = 30; disparity 60 bytes -> mask at 64; mask ends 94 -> confidence at 128;
        // confidence ends 158 -> depth at 192, ends 312.
        let l = DisparityLayout::new(10, 3, true);
        assert_eq!(l.mask_offset, 64);
        assert_eq!(l.confidence_offset, 128);
        assert_eq!(l.depth_offset, Some(192));
        assert_eq!(l.payload_bytes, 312);
        let l = DisparityLayout::new(10, 3, false);
        assert_eq!(l.confidence_offset, 128);
        assert_eq!(l.payload_bytes, 158);
        assert_eq!(l.depth_offset, None);
    }

    #[test]
    fn frame_validation_rejects_each_fault() {
        let g = FrameGeometry::rgb(8, 4);
        let h = g.header(3, 10);
        let n = blocks_for(g.payload_bytes()) * 64;
        assert_eq!(n, 192); // 2 images x 8 px x 4 rows x 3 B, already a multiple of 64
        assert_eq!(h.validate(n), Ok(g));
        let mut b = h;
        b.magic = 0;
        assert!(matches!(b.validate(n), Err(Malformed::Magic(0))));
        let mut b = h;
        b.layout_version = 1;
        assert!(matches!(b.validate(n), Err(Malformed::Version(1))));
        let mut b = h;
        b.width = 9; // 9 x 3 bytes do not fit the 24-byte stride
        assert!(matches!(b.validate(n), Err(Malformed::Stride(_))));
        let mut b = h;
        b.image_bytes += 3;
        assert!(matches!(b.validate(n), Err(Malformed::Size(_))));
        let mut b = h;
        b.height = 0;
        assert!(matches!(b.validate(n), Err(Malformed::Size(_))));
        let mut b = h;
        b.pixel_format = 7;
        assert!(matches!(b.validate(n), Err(Malformed::PixelFormat(7))));
        assert!(matches!(h.validate(n - 64), Err(Malformed::Truncated(_))));
        // A header describing a taller image than the payload holds.
        let mut b = h;
        b.height = 5;
        b.image_bytes = 5 * 24;
        assert!(matches!(b.validate(n), Err(Malformed::Truncated(_))));
        assert!(FrameHeader::default().validate(0).is_err());
    }

    #[test]
    fn intrinsics_are_validated() {
        let g = FrameGeometry::rgb(8, 4);
        let n = blocks_for(g.payload_bytes()) * 64;
        let bad: [fn(&mut FrameHeader); 10] = [
            |h| h.focal_px = f32::NAN,
            |h| h.focal_px = f32::INFINITY,
            |h| h.focal_px = 0.0,
            |h| h.focal_px = -721.5,
            |h| h.baseline_m = -0.54,
            |h| h.baseline_m = f32::NAN,
            |h| h.cx = -0.5,
            |h| h.cx = 8.5,
            |h| h.cy = 4.01,
            |h| h.cy = f32::NAN,
        ];
        for (k, fault) in bad.iter().enumerate() {
            let mut h = g.header(0, 1);
            fault(&mut h);
            let e = h.validate(n).expect_err(&format!("fault {k} accepted"));
            assert_eq!(e.cause(), RejectCause::Intrinsics, "fault {k}: {e}");
            assert!(e.to_string().starts_with("intrinsics: "), "{e}");
        }
        // The image's edges are inside.
        for (cx, cy) in [(0.0, 0.0), (8.0, 4.0)] {
            let mut h = g.header(0, 1);
            (h.cx, h.cy) = (cx, cy);
            assert!(h.validate(n).is_ok());
        }
        // A publisher cannot be created with unusable intrinsics either.
        let mut b = g;
        b.baseline_m = 0.0;
        assert!(matches!(b.check(), Err(Malformed::Intrinsics(_))));
    }

    #[test]
    fn reject_counts_by_cause() {
        let mut c = RejectCounts::default();
        assert_eq!(c.to_string(), "none");
        c.add(RejectCause::Intrinsics);
        c.add(RejectCause::Magic);
        c.add(RejectCause::Intrinsics);
        assert_eq!(c.total(), 3);
        assert_eq!(c.get(RejectCause::Intrinsics), 2);
        assert_eq!(c.to_string(), "magic 1, intrinsics 2");
        let before = c;
        c.add(RejectCause::Truncated);
        assert_eq!(c.since(&before).to_string(), "truncated 1");
        let names: Vec<&str> = RejectCause::ALL.iter().map(|c| c.name()).collect();
        assert_eq!(
            names,
            [
                "magic",
                "version",
                "size",
                "stride",
                "pixel_format",
                "truncated",
                "intrinsics"
            ]
        );
    }

    #[test]
    fn disparity_validation() {
        let h = DisparityHeader {
            magic: DISPARITY_MAGIC,
            layout_version: LAYOUT_VERSION,
            width: 10,
            height: 3,
            flags: DISPARITY_HAS_DEPTH,
            ..Default::default()
        };
        assert!(h.validate(320).is_ok()); // 312 rounded up to 64
        assert!(h.validate(312).is_err());
        // the version-1 length (no confidence section: 248 rounded up to 256)
        assert!(matches!(h.validate(256), Err(Malformed::Truncated(_))));
        let mut b = h;
        b.magic = FRAME_MAGIC;
        assert!(b.validate(320).is_err());
        // a version-1 header is rejected by its version, before its sizes are looked at
        let mut b = h;
        b.layout_version = 1;
        assert_eq!(b.validate(256), Err(Malformed::Version(1)));
        assert_eq!(b.validate(256).unwrap_err().cause(), RejectCause::Version);
    }
}
