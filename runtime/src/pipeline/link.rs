//! The bounded lock-free queue between two stages, with its consumer's parker.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use crossbeam::queue::ArrayQueue;
use crossbeam::sync::{Parker, Unparker};

use super::Counters;
use crate::frame::FrameSlot;

/// One bounded queue between two stages, with the consumer's unparker.
pub(super) struct Link {
    queue: ArrayQueue<Box<FrameSlot>>,
    closed: AtomicBool,
    wake: Unparker,
}

impl Link {
    pub(super) fn new(capacity: usize) -> (Arc<Link>, Parker) {
        let parker = Parker::new();
        let link = Arc::new(Link {
            queue: ArrayQueue::new(capacity.max(1)),
            closed: AtomicBool::new(false),
            wake: parker.unparker().clone(),
        });
        (link, parker)
    }

    /// FIFO push; the queue holds every slot, so it cannot be full. Should it be, the slot goes
    /// back to the free list (never lost) and the frame counts as a stage error.
    pub(super) fn push(
        &self,
        slot: Box<FrameSlot>,
        free: &ArrayQueue<Box<FrameSlot>>,
        c: &Counters,
    ) {
        self.recycle_and_wake(self.queue.push(slot).err(), free, &c.dropped_error);
    }

    /// Newest-wins push: a waiting frame is replaced and recycled.
    pub(super) fn replace(
        &self,
        slot: Box<FrameSlot>,
        free: &ArrayQueue<Box<FrameSlot>>,
        c: &Counters,
    ) {
        self.recycle_and_wake(self.queue.force_push(slot), free, &c.dropped_superseded);
    }

    /// After a push: a slot that did not stay queued (`left_out`) is counted in `dropped` and
    /// goes back to the free list; either way the consumer is woken.
    fn recycle_and_wake(
        &self,
        left_out: Option<Box<FrameSlot>>,
        free: &ArrayQueue<Box<FrameSlot>>,
        dropped: &AtomicU64,
    ) {
        if let Some(slot) = left_out {
            dropped.fetch_add(1, Ordering::AcqRel);
            let _ = free.push(slot);
        }
        self.wake.unpark();
    }

    pub(super) fn close(&self) {
        self.closed.store(true, Ordering::Release);
        self.wake.unpark();
    }

    /// Next slot, parking while empty; `None` once the producer closed and the queue is empty.
    pub(super) fn next(&self, parker: &Parker, poll: Duration) -> Option<Box<FrameSlot>> {
        loop {
            if let Some(s) = self.queue.pop() {
                return Some(s);
            }
            if self.closed.load(Ordering::Acquire) {
                return self.queue.pop();
            }
            parker.park_timeout(poll);
        }
    }
}
