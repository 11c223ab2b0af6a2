//! The stereo-frame service: [`FramePublisher`] (the camera) and [`FrameSubscriber`] (the runtime,
//! recorders). Images are written in place into the loaned shared-memory sample and read in place
//! by the subscribers: no frame copy between processes.

use std::time::Duration;

use iceoryx2::prelude::*;

use crate::channel::{Loan, SampleOf, Sender, ServiceSubscriber, wire_service};
use crate::layout::{FrameGeometry, FrameHeader, as_bytes, as_bytes_mut};
use crate::service::{Qos, Result, ServiceNames, monotonic_ns};

wire_service!(
    FrameHeader => StereoFrame { geometry: FrameGeometry },
    sequence: frame_id,
    services: (stereo, stereo_event),
    qos: frames,
);

/// Publishes stereo frames of one fixed geometry.
pub struct FramePublisher {
    sender: Sender<FrameHeader>,
    geometry: FrameGeometry,
    next_id: u64,
}

/// A loaned, not yet published frame: write the images in place, adjust the header, publish.
/// The header comes prefilled from the geometry with the next frame id and the loan time as
/// capture time. The payload holds two images of `P` = [`FrameGeometry::image_bytes`] bytes.
pub type LoanedFrame<'a> = Loan<'a, FrameHeader, usize>;

impl LoanedFrame<'_> {
    /// Left and right image bytes in shared memory. Contents are whatever the previous user of
    /// the buffer left: write every byte.
    pub fn images_mut(&mut self) -> (&mut [u8], &mut [u8]) {
        let n = self.payload;
        as_bytes_mut(self.sample.payload_mut())[..2 * n].split_at_mut(n)
    }

    /// Sends the frame and notifies the subscribers; returns its frame id.
    pub fn publish(self) -> Result<u64> {
        let id = self.header().frame_id;
        self.send()?;
        Ok(id)
    }
}

impl FramePublisher {
    /// Opens (or creates) the stereo-frame service under `names` with [`Qos::frames`].
    pub fn new(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        geometry: FrameGeometry,
    ) -> Result<Self> {
        Self::with_qos(node, names, geometry, &Qos::frames())
    }

    pub fn with_qos(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        geometry: FrameGeometry,
        qos: &Qos,
    ) -> Result<Self> {
        geometry.check()?;
        let sender = Sender::new(
            node,
            &names.stereo,
            &names.stereo_event,
            qos,
            geometry.payload_bytes(),
        )?;
        Ok(Self {
            sender,
            geometry,
            next_id: 0,
        })
    }

    pub fn geometry(&self) -> &FrameGeometry {
        &self.geometry
    }

    /// The id the next loaned frame gets (frame ids increase by one per loan).
    pub fn next_frame_id(&self) -> u64 {
        self.next_id
    }

    pub fn set_next_frame_id(&mut self, id: u64) {
        self.next_id = id;
    }

    /// Subscribers currently connected to the service.
    pub fn subscriber_count(&self) -> usize {
        self.sender.subscriber_count()
    }

    /// Loans the next frame (header prefilled, capture time = now).
    pub fn loan(&mut self) -> Result<LoanedFrame<'_>> {
        let mut frame = self.sender.loan(self.geometry.image_bytes())?;
        *frame.header_mut() = self.geometry.header(self.next_id, monotonic_ns());
        self.next_id += 1;
        Ok(frame)
    }

    /// Loans a frame, lets `fill(header, left, right)` write it in place, publishes it.
    /// Returns the frame id.
    pub fn publish_with<F>(&mut self, fill: F) -> Result<u64>
    where
        F: FnOnce(&mut FrameHeader, &mut [u8], &mut [u8]),
    {
        let mut frame = self.loan()?;
        // The header is 64 bytes: fill a copy (iceoryx2 lends header and payload separately).
        let mut header = *frame.header();
        let (left, right) = frame.images_mut();
        fill(&mut header, left, right);
        *frame.header_mut() = header;
        frame.publish()
    }
}

/// A received, validated stereo frame, read in place from shared memory. Holding it keeps the
/// buffer borrowed (at most [`Qos::subscriber_borrowed`] at once); drop it when done.
pub struct StereoFrame {
    sample: SampleOf<FrameHeader>,
    geometry: FrameGeometry,
}

impl StereoFrame {
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }
    pub fn geometry(&self) -> &FrameGeometry {
        &self.geometry
    }
    pub fn frame_id(&self) -> u64 {
        self.header().frame_id
    }
    pub fn capture_time_ns(&self) -> u64 {
        self.header().capture_time_ns
    }
    /// Left image bytes (rows of `row_stride` bytes).
    pub fn left(&self) -> &[u8] {
        &as_bytes(self.sample.payload())[..self.geometry.image_bytes()]
    }
    /// Right image bytes.
    pub fn right(&self) -> &[u8] {
        let n = self.geometry.image_bytes();
        &as_bytes(self.sample.payload())[n..2 * n]
    }
    /// Row `y` of the left image, `width * bpp` bytes (stride padding excluded).
    pub fn left_row(&self, y: usize) -> &[u8] {
        self.row(self.left(), y)
    }
    pub fn right_row(&self, y: usize) -> &[u8] {
        self.row(self.right(), y)
    }
    fn row<'a>(&self, img: &'a [u8], y: usize) -> &'a [u8] {
        let g = &self.geometry;
        let start = y * g.row_stride as usize;
        &img[start..start + g.width as usize * g.pixel_format.bytes_per_pixel()]
    }
}

/// Subscribes to stereo frames: latest frame wins, drops and malformed headers counted.
pub type FrameSubscriber = ServiceSubscriber<FrameHeader>;

impl FrameSubscriber {
    /// Time since the last valid frame (or since creation).
    pub fn since_last_frame(&self) -> Duration {
        self.since_last()
    }
}
