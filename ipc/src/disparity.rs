//! The disparity service: [`DisparityPublisher`] (the runtime) and [`DisparitySubscriber`]
//! (planner, `gousm-sink`, recorders). Payload layout in [`crate::layout`]: f16 disparity bits,
//! u8 occlusion mask, u8 confidence, optional f32 depth, each section 64-byte aligned, read in
//! place.

use half::f16;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
use iceoryx2::prelude::*;

use crate::channel::{Loan, SampleOf, Sender, ServiceSubscriber, wire_service};
use crate::layout::{
    DISPARITY_HAS_CONFIDENCE, DISPARITY_HAS_DEPTH, DISPARITY_HAS_MASK, DISPARITY_MAGIC,
    DisparityHeader, DisparityLayout, LAYOUT_VERSION, MAX_STAGE_STAMPS, as_bytes, as_bytes_mut,
    stage,
};
use crate::service::{IpcError, Qos, Result, ServiceNames, monotonic_ns};

wire_service!(
    DisparityHeader => DisparitySample { layout: DisparityLayout },
    sequence: source_frame_id,
    services: (disparity, disparity_event),
    qos: disparity,
);

/// Reinterprets a 64-byte aligned byte section as `T` (`u16` or `f32`: every bit pattern valid).
fn cast<T: Copy>(bytes: &[u8]) -> Option<&[T]> {
    // SAFETY: T is u16 or f32 (private helper), for which every bit pattern is a valid value;
    // align_to only yields the correctly aligned middle part.
    let (pre, mid, post) = unsafe { bytes.align_to::<T>() };
    (pre.is_empty() && post.is_empty()).then_some(mid)
}

fn cast_mut<T: Copy>(bytes: &mut [u8]) -> Option<&mut [T]> {
    // SAFETY: as in `cast`.
    let (pre, mid, post) = unsafe { bytes.align_to_mut::<T>() };
    (pre.is_empty() && post.is_empty()).then_some(mid)
}

/// Per-frame metadata of a disparity sample (everything in the header but the sizes).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DisparityMeta {
    pub source_frame_id: u64,
    pub capture_time_ns: u64,
    /// CLOCK_MONOTONIC ns per stage ([`stage`] indices); `stage::PUBLISHED` is stamped by the
    /// publisher.
    pub stage_done_ns: [u64; MAX_STAGE_STAMPS],
    pub anytime_stage: u32,
    pub focal_px: f32,
    pub baseline_m: f32,
    /// Principal point of the left view (pixels), for consumers that back-project (point clouds).
    pub cx: f32,
    pub cy: f32,
}

/// Sections of a loaned disparity sample, all in shared memory.
pub struct DisparitySections<'a> {
    /// f16 bits, `width * height`.
    pub disparity: &'a mut [u16],
    /// 1 = occluded, `width * height`.
    pub mask: &'a mut [u8],
    /// `round(255 c)`, 255 = most confident, `width * height`.
    pub confidence: &'a mut [u8],
    /// Metres, present when the publisher was created with depth.
    pub depth: Option<&'a mut [f32]>,
}

/// Publishes disparity maps of one fixed size.
pub struct DisparityPublisher {
    sender: Sender<DisparityHeader>,
    width: u32,
    height: u32,
    layout: DisparityLayout,
}

/// A loaned, not yet published disparity sample; `P`, the section layout. The header comes
/// prefilled with magic, version, sizes and flags (mask flag clear).
pub type LoanedDisparity<'a> = Loan<'a, DisparityHeader, DisparityLayout>;

impl LoanedDisparity<'_> {
    pub fn sections_mut(&mut self) -> Result<DisparitySections<'_>> {
        let l = self.payload;
        let payload = as_bytes_mut(self.sample.payload_mut());
        let (disp, rest) = payload.split_at_mut(l.mask_offset);
        let (mask, rest) = rest.split_at_mut(l.confidence_offset - l.mask_offset);
        let (confidence, rest) = rest.split_at_mut(l.pixels);
        let disparity = cast_mut::<u16>(&mut disp[..2 * l.pixels])
            .ok_or_else(|| IpcError::Shape("disparity section is not 2-byte aligned".into()))?;
        let depth = match l.depth_offset {
            Some(off) => {
                let start = off - l.confidence_offset - l.pixels;
                Some(
                    cast_mut::<f32>(&mut rest[start..start + 4 * l.pixels]).ok_or_else(|| {
                        IpcError::Shape("depth section is not 4-byte aligned".into())
                    })?,
                )
            }
            None => None,
        };
        Ok(DisparitySections {
            disparity,
            mask: &mut mask[..l.pixels],
            confidence,
            depth,
        })
    }

    /// Stamps `stage::PUBLISHED`, sends, notifies.
    pub fn publish(mut self) -> Result<()> {
        self.header_mut().stage_done_ns[stage::PUBLISHED] = monotonic_ns();
        self.send()
    }
}

impl DisparityPublisher {
    /// Opens (or creates) the disparity service under `names` with [`Qos::disparity`].
    pub fn new(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        width: u32,
        height: u32,
        with_depth: bool,
    ) -> Result<Self> {
        Self::with_qos(node, names, width, height, with_depth, &Qos::disparity())
    }

    pub fn with_qos(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        width: u32,
        height: u32,
        with_depth: bool,
        qos: &Qos,
    ) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(IpcError::Shape(format!(
                "zero-sized disparity {width}x{height}"
            )));
        }
        let layout = DisparityLayout::new(width, height, with_depth);
        let sender = Sender::new(
            node,
            &names.disparity,
            &names.disparity_event,
            qos,
            layout.payload_bytes,
        )?;
        Ok(Self {
            sender,
            width,
            height,
            layout,
        })
    }

    pub fn layout(&self) -> &DisparityLayout {
        &self.layout
    }

    pub fn subscriber_count(&self) -> usize {
        self.sender.subscriber_count()
    }

    /// Loans a sample; header prefilled from `meta` and the sizes.
    pub fn loan(&mut self, meta: &DisparityMeta) -> Result<LoanedDisparity<'_>> {
        let mut loan = self.sender.loan(self.layout)?;
        *loan.header_mut() = DisparityHeader {
            magic: DISPARITY_MAGIC,
            layout_version: LAYOUT_VERSION,
            source_frame_id: meta.source_frame_id,
            capture_time_ns: meta.capture_time_ns,
            stage_done_ns: meta.stage_done_ns,
            anytime_stage: meta.anytime_stage,
            width: self.width,
            height: self.height,
            flags: if self.layout.depth_offset.is_some() {
                DISPARITY_HAS_DEPTH
            } else {
                0
            },
            focal_px: meta.focal_px,
            baseline_m: meta.baseline_m,
            cx: meta.cx,
            cy: meta.cy,
        };
        Ok(loan)
    }

    /// [`DisparityPublisher::publish_outputs`] without a confidence (its section zero, its flag
    /// clear).
    pub fn publish(
        &mut self,
        meta: &DisparityMeta,
        disparity: &[f32],
        mask: Option<&[u8]>,
    ) -> Result<()> {
        self.publish_outputs(
            meta,
            &DisparityOutputs {
                disparity,
                mask,
                confidence: None,
            },
        )
    }

    /// Converts the disparity (pixels, `width * height`) to f16 in place in shared memory,
    /// copies the mask and the confidence (each zeroed when `None`, its flag set when given),
    /// computes depth `focal * baseline / d` (0 where `d <= 0` or not finite) when enabled, and
    /// publishes. No allocation.
    pub fn publish_outputs(&mut self, meta: &DisparityMeta, out: &DisparityOutputs) -> Result<()> {
        self.check_outputs(out)?;
        let fb = meta.focal_px * meta.baseline_m;
        let mut loaned = self.loan(meta)?;
        let flags = &mut loaned.header_mut().flags;
        if out.mask.is_some() {
            *flags |= DISPARITY_HAS_MASK;
        }
        if out.confidence.is_some() {
            *flags |= DISPARITY_HAS_CONFIDENCE;
        }
        let s = loaned.sections_mut()?;
        s.disparity
            .reinterpret_cast_mut::<f16>()
            .convert_from_f32_slice(out.disparity);
        copy_or_zero(s.mask, out.mask);
        copy_or_zero(s.confidence, out.confidence);
        if let Some(depth) = s.depth {
            for (z, &d) in depth.iter_mut().zip(out.disparity) {
                *z = if d > 0.0 && d.is_finite() {
                    fb / d
                } else {
                    0.0
                };
            }
        }
        loaned.publish()
    }

    /// Every given section has `width * height` values.
    fn check_outputs(&self, out: &DisparityOutputs) -> Result<()> {
        let n = self.layout.pixels;
        let len = |v: Option<&[u8]>| v.map(<[u8]>::len);
        if out.disparity.len() != n
            || len(out.mask).is_some_and(|l| l != n)
            || len(out.confidence).is_some_and(|l| l != n)
        {
            return Err(IpcError::Shape(format!(
                "disparity {} / mask {:?} / confidence {:?} values for a {}x{} publisher",
                out.disparity.len(),
                len(out.mask),
                len(out.confidence),
                self.width,
                self.height
            )));
        }
        Ok(())
    }
}

/// The per-pixel outputs [`DisparityPublisher::publish_outputs`] publishes, `width * height`
/// values each.
#[derive(Clone, Copy, Debug)]
pub struct DisparityOutputs<'a> {
    /// Pixels (f32; published as f16).
    pub disparity: &'a [f32],
    /// 1 = occluded; `None`: no mask computed.
    pub mask: Option<&'a [u8]>,
    /// `round(255 c)`, 255 = most confident; `None`: no confidence computed.
    pub confidence: Option<&'a [u8]>,
}

fn copy_or_zero(dst: &mut [u8], src: Option<&[u8]>) {
    match src {
        Some(v) => dst.copy_from_slice(v),
        None => dst.fill(0),
    }
}

/// A received, validated disparity sample, read in place.
pub struct DisparitySample {
    sample: SampleOf<DisparityHeader>,
    layout: DisparityLayout,
}

impl DisparitySample {
    pub fn header(&self) -> &DisparityHeader {
        self.sample.user_header()
    }
    pub fn layout(&self) -> &DisparityLayout {
        &self.layout
    }
    pub fn width(&self) -> usize {
        self.header().width as usize
    }
    pub fn height(&self) -> usize {
        self.header().height as usize
    }
    /// Disparity as f16 bits (validated alignment: empty only if the segment were misaligned,
    /// which the service's 64-byte payload alignment rules out).
    pub fn disparity_bits(&self) -> &[u16] {
        let p = &as_bytes(self.sample.payload())[..2 * self.layout.pixels];
        cast::<u16>(p).unwrap_or(&[])
    }
    pub fn disparity_f16(&self) -> &[f16] {
        self.disparity_bits().reinterpret_cast()
    }
    /// Converts the disparity to f32 into `out` (`width * height`).
    pub fn disparity_into(&self, out: &mut [f32]) -> Result<()> {
        let src = self.disparity_f16();
        if out.len() != src.len() {
            return Err(IpcError::Shape(format!(
                "output has {} values, disparity {}",
                out.len(),
                src.len()
            )));
        }
        src.convert_to_f32_slice(out);
        Ok(())
    }
    /// Occlusion mask, 1 = occluded (all zero unless `flags` has `DISPARITY_HAS_MASK`).
    pub fn mask(&self) -> &[u8] {
        let o = self.layout.mask_offset;
        &as_bytes(self.sample.payload())[o..o + self.layout.pixels]
    }
    /// Confidence, `round(255 c)` with 255 = most confident and 0 = none, in place; `None` when
    /// the publisher computed no confidence (flag `DISPARITY_HAS_CONFIDENCE` clear).
    pub fn confidence(&self) -> Option<&[u8]> {
        if self.header().flags & DISPARITY_HAS_CONFIDENCE == 0 {
            return None;
        }
        let o = self.layout.confidence_offset;
        Some(&as_bytes(self.sample.payload())[o..o + self.layout.pixels])
    }
    /// Depth in metres, when present.
    pub fn depth(&self) -> Option<&[f32]> {
        let o = self.layout.depth_offset?;
        cast::<f32>(&as_bytes(self.sample.payload())[o..o + 4 * self.layout.pixels])
    }
    /// Whole payload bytes (layout length, padding excluded; for checksums and recorders).
    pub fn payload(&self) -> &[u8] {
        &as_bytes(self.sample.payload())[..self.layout.payload_bytes]
    }
}

/// Subscribes to disparity: latest wins, drops and malformed headers counted.
pub type DisparitySubscriber = ServiceSubscriber<DisparityHeader>;
