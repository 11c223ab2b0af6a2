//! Camera sources for `gousm-camera`: the synthetic drive, a folder of stereo PNGs or a KITTI raw
//! drive (decoded ahead on a loader thread), and a test pattern generated in place.
//!
//! The loader thread decodes (or renders) into recycled RGB8 buffers and hands them over a
//! bounded queue; the publishing thread copies each pair once, into the loaned shared-memory
//! sample. Decoding therefore never holds up the publishing clock (a frame that is not ready
//! at its tick is published late and counted).

use std::path::PathBuf;
use std::thread::JoinHandle;

use crossbeam::channel::{Receiver, Sender, bounded};
use gousm_geom::io::datasets::StereoPairPaths;
use gousm_geom::synth::{Drive, SynthConfig};

/// One decoded stereo pair, RGB8, tightly packed rows.
#[derive(Clone, Debug, Default)]
pub struct StereoImages {
    /// Index in the source sequence.
    pub index: u64,
    pub width: u32,
    pub height: u32,
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    /// Intrinsics when the source knows them (synthetic drive).
    pub focal_px: Option<f32>,
    pub baseline_m: Option<f32>,
}

/// What the loader thread produces.
#[derive(Clone, Debug)]
pub enum SourceKind {
    /// `gousm_geom::synth::Drive` with this config and seed (endless).
    Synthetic { config: SynthConfig, seed: u64 },
    /// Stereo pairs from files; each is centre-cropped to `width x height` (`None`: the first
    /// image's size, later images must match).
    Pairs {
        pairs: Vec<StereoPairPaths>,
        size: Option<(u32, u32)>,
        repeat: bool,
    },
}

/// Fills a deterministic test pattern for frame `frame_id` (tests recompute it to check content).
pub fn pattern_fill(seed: u64, frame_id: u64, left: &mut [u8], right: &mut [u8]) {
    let k = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ frame_id.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    let a = (k >> 7) as u8 | 1;
    let b = (k >> 23) as u8;
    for (i, p) in left.iter_mut().enumerate() {
        *p = (i as u8).wrapping_mul(a).wrapping_add(b);
    }
    for (i, p) in right.iter_mut().enumerate() {
        *p = (i as u8).wrapping_mul(a).wrapping_add(b ^ 0x5a);
    }
}

/// Centre-crops `img` to `w x h` into `out` (RGB8); `None` if the image is smaller.
fn crop_into(img: &image::RgbImage, w: u32, h: u32, out: &mut Vec<u8>) -> Option<()> {
    let (iw, ih) = img.dimensions();
    if iw < w || ih < h {
        return None;
    }
    let (x0, y0) = ((iw - w) / 2, (ih - h) / 2);
    out.clear();
    let raw = img.as_raw();
    for y in y0..y0 + h {
        let start = (y as usize * iw as usize + x0 as usize) * 3;
        out.extend_from_slice(&raw[start..start + w as usize * 3]);
    }
    Some(())
}

/// Why a source could not give a frame. Each names the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A missing or unreadable image, or a folder that holds no pairs.
    #[error(transparent)]
    File(#[from] gousm_geom::GeomError),
    #[error("{}: image is {}x{}, smaller than the stream's {}x{}", path.display(), got.0, got.1, want.0, want.1)]
    TooSmall {
        path: PathBuf,
        got: (u32, u32),
        want: (u32, u32),
    },
}

fn load_pair(
    p: &StereoPairPaths,
    size: &mut Option<(u32, u32)>,
    buf: &mut StereoImages,
) -> Result<(), SourceError> {
    let left = gousm_geom::io::read_rgb(&p.left)?;
    let right = gousm_geom::io::read_rgb(&p.right)?;
    let (w, h) = *size.get_or_insert(left.dimensions());
    for (img, path, out) in [
        (&left, &p.left, &mut buf.left),
        (&right, &p.right, &mut buf.right),
    ] {
        crop_into(img, w, h, out).ok_or_else(|| SourceError::TooSmall {
            path: path.clone(),
            got: img.dimensions(),
            want: (w, h),
        })?;
    }
    buf.width = w;
    buf.height = h;
    Ok(())
}

/// A loader thread reading ahead `depth` pairs.
pub struct Loader {
    rx: Receiver<Result<StereoImages, SourceError>>,
    recycle: Sender<StereoImages>,
    handle: Option<JoinHandle<()>>,
}

impl Loader {
    /// Starts the thread. `start` skips that many source frames.
    pub fn spawn(kind: SourceKind, start: u64, depth: usize) -> Self {
        let depth = depth.max(1);
        let (tx, rx) = bounded::<Result<StereoImages, SourceError>>(depth);
        let (recycle, spare) = bounded::<StereoImages>(depth + 2);
        let handle = std::thread::Builder::new()
            .name("gousm-camera-loader".into())
            .spawn(move || {
                let drive = match &kind {
                    SourceKind::Synthetic { config, seed } => {
                        Some(Drive::new(config.clone(), *seed))
                    }
                    SourceKind::Pairs { .. } => None,
                };
                // Files: the first image fixes the stream's size unless one was given.
                let mut stream_size = match &kind {
                    SourceKind::Pairs { size, .. } => *size,
                    SourceKind::Synthetic { .. } => None,
                };
                let mut index = start;
                loop {
                    let mut buf = spare.try_recv().unwrap_or_default();
                    buf.index = index;
                    let item = match (&kind, &drive) {
                        (_, Some(drive)) => {
                            let s = drive.frame(index);
                            buf.width = s.left.width();
                            buf.height = s.left.height();
                            buf.left.clear();
                            buf.left.extend_from_slice(s.left.as_raw());
                            buf.right.clear();
                            buf.right.extend_from_slice(s.right.as_raw());
                            buf.focal_px = Some(s.focal_px);
                            buf.baseline_m = Some(s.baseline_m);
                            Ok(buf)
                        }
                        (SourceKind::Pairs { pairs, repeat, .. }, None) => {
                            let n = pairs.len() as u64;
                            if n == 0 || (!repeat && index >= n) {
                                return; // end of the sequence: closing the channel says so
                            }
                            load_pair(&pairs[(index % n) as usize], &mut stream_size, &mut buf)
                                .map(|()| buf)
                        }
                        (SourceKind::Synthetic { .. }, None) => return,
                    };
                    let failed = item.is_err();
                    if tx.send(item).is_err() || failed {
                        return;
                    }
                    index += 1;
                }
            })
            .ok();
        Self {
            rx,
            recycle,
            handle,
        }
    }

    /// The next pair, blocking; `None` at the end of a finite source.
    pub fn next(&self) -> Option<Result<StereoImages, SourceError>> {
        self.rx.recv().ok()
    }

    /// Whether the next pair is already decoded.
    pub fn ready(&self) -> bool {
        !self.rx.is_empty()
    }

    /// Gives a buffer back for reuse.
    pub fn recycle(&self, buf: StereoImages) {
        let _ = self.recycle.try_send(buf);
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        stop_worker(&mut self.rx, &mut self.handle);
    }
}

/// Unblocks a worker thread that sends into `rx` (its send fails once the receiver is gone) and
/// waits until it has finished what it was doing (the frame it was loading or rendering).
fn stop_worker<T>(rx: &mut Receiver<T>, handle: &mut Option<JoinHandle<()>>) {
    let (_, dead_rx) = bounded(0);
    *rx = dead_rx;
    if let Some(h) = handle.take() {
        let _ = h.join();
    }
}

/// The synthetic drive rendered once into a ring of `n` frames, published in a loop: after the
/// ring is full, a synthetic camera costs what a real one costs (a copy into shared memory per
/// frame) instead of a core of rendering. The frames are rendered in order on a background
/// thread at the lowest scheduling priority (nice 19, so a runtime starting beside it keeps the
/// CPU), and the camera starts publishing with the first one: until the ring is full,
/// [`Ring::frame`] repeats the newest rendered frame when the next one is not ready yet.
pub struct Ring {
    frames: Vec<StereoImages>,
    n: usize,
    rx: Receiver<StereoImages>,
    handle: Option<JoinHandle<()>>,
}

impl Ring {
    /// Starts rendering frames `start .. start + n` (`n >= 1`) of the drive of `config` and
    /// `seed`, and waits for the first.
    pub fn render(config: &SynthConfig, seed: u64, start: u64, n: usize) -> Option<Self> {
        let n = n.max(1);
        let (tx, rx) = bounded::<StereoImages>(n);
        let config = config.clone();
        let handle = std::thread::Builder::new()
            .name("gousm-camera-ring".into())
            .spawn(move || {
                lower_thread_priority(19);
                let drive = Drive::new(config, seed);
                for index in start..start + n as u64 {
                    let s = drive.frame(index);
                    let frame = StereoImages {
                        index,
                        width: s.left.width(),
                        height: s.left.height(),
                        left: s.left.into_raw(),
                        right: s.right.into_raw(),
                        focal_px: Some(s.focal_px),
                        baseline_m: Some(s.baseline_m),
                    };
                    if tx.send(frame).is_err() {
                        return; // the camera stopped
                    }
                }
            })
            .ok()?;
        let first = rx.recv().ok()?;
        Some(Self {
            frames: vec![first],
            n,
            rx,
            handle: Some(handle),
        })
    }

    /// The frame to publish as the `k`-th (0-based): frame `k % n` of the ring. While that one
    /// is not rendered yet: with `wait`, waits for it (a camera without a clock to keep);
    /// without, the newest rendered frame (a camera that keeps its rate).
    pub fn frame(&mut self, k: u64, wait: bool) -> &StereoImages {
        let want = (k % self.n as u64) as usize;
        while self.frames.len() < self.n {
            let next = if wait && want >= self.frames.len() {
                self.rx.recv().ok()
            } else {
                self.rx.try_recv().ok()
            };
            match next {
                Some(f) => self.frames.push(f),
                None => break,
            }
        }
        &self.frames[want.min(self.frames.len() - 1)]
    }

    /// Waits until every frame of the ring is rendered (or the renderer stopped).
    pub fn wait_all(&mut self) {
        while self.frames.len() < self.n {
            match self.rx.recv() {
                Ok(f) => self.frames.push(f),
                Err(_) => break,
            }
        }
    }

    /// Frames rendered so far.
    pub fn rendered(&self) -> usize {
        self.frames.len()
    }

    pub fn first(&self) -> &StereoImages {
        &self.frames[0]
    }
}

impl Drop for Ring {
    fn drop(&mut self) {
        stop_worker(&mut self.rx, &mut self.handle);
    }
}

/// Sets the calling thread's nice value to `nice` (Linux: per thread). Best effort: a failure
/// leaves the priority as it was.
fn lower_thread_priority(nice: i32) {
    // SAFETY: gettid has no preconditions; setpriority only reads its arguments.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        let _ = libc::setpriority(libc::PRIO_PROCESS, tid, nice);
    }
}

/// Paths of the pairs in `dir`: a KITTI raw drive (`image_02/data`), a KITTI training folder or
/// a plain `left/` + `right/` folder.
pub fn pairs_in(dir: &std::path::Path) -> Result<Vec<StereoPairPaths>, SourceError> {
    Ok(gousm_geom::io::datasets::detect(dir)?)
}

/// `PathBuf` helper for the CLI.
pub fn is_dir(p: &str) -> Option<PathBuf> {
    let p = PathBuf::from(p);
    p.is_dir().then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SynthConfig {
        SynthConfig {
            width: 32,
            height: 16,
            ..Default::default()
        }
    }

    #[test]
    fn ring_loops_over_the_drive_and_repeats_the_newest_frame_until_the_next_is_ready() {
        let mut ring = Ring::render(&small(), 4, 10, 3).expect("renderer");
        // Without waiting: the newest rendered frame while frame 2 is not ready yet.
        let newest = ring.frame(2, false).index;
        assert_eq!(newest, 10 + (ring.rendered() as u64 - 1).min(2));
        // Waiting: exactly frame k % 3 of the drive, which is the drive's own frame.
        let drive = Drive::new(small(), 4);
        for k in [0u64, 1, 2, 3, 4, 8] {
            let f = ring.frame(k, true);
            assert_eq!(f.index, 10 + k % 3, "k = {k}");
            assert_eq!(f.left, drive.frame(10 + k % 3).left.into_raw(), "k = {k}");
        }
        assert_eq!(ring.rendered(), 3);
        assert_eq!(ring.frame(7, false).index, 11);
        let mut all = Ring::render(&small(), 4, 0, 2).expect("renderer");
        all.wait_all();
        assert_eq!(all.rendered(), 2);
    }
}
