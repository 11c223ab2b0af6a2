//! What a run measured: the stages' latency recorders and the report printed (markdown) and
//! written (JSON) when the pipeline stops.

use super::CounterSnapshot;
use crate::deadline::MAX_STAGES;
use crate::stats::{LatencyRecorder, Summary};

/// Latency recorders of all stages, returned when the pipeline stops.
#[derive(Clone, Debug)]
pub struct StageStats {
    /// Capture stamp to the frame being in a slot (IPC transport + conversion into the input).
    pub capture_to_receive: LatencyRecorder,
    /// The source's rows converted into the slot's network input (no copy of the images).
    pub receive: LatencyRecorder,
    /// Waiting in front of the forward stage.
    pub queue: LatencyRecorder,
    /// Forward pass, all stages together.
    pub forward: LatencyRecorder,
    /// Forward pass per last stage.
    pub forward_by_stage: Vec<LatencyRecorder>,
    /// Upsampling + occlusion mask + GOAPP + depth/f16 outputs (service time, without the wait
    /// in front of the stage).
    pub post: LatencyRecorder,
    /// The occlusion mask alone, and GOAPP alone (fixed-latency figure).
    pub occlusion: LatencyRecorder,
    pub goapp: LatencyRecorder,
    pub publish: LatencyRecorder,
    /// Capture to published (what the pipeline adds end to end; the sink adds the last hop).
    pub end_to_end: LatencyRecorder,
    /// Forward passes run with `i + 1` threads, where the count is tuned (empty: fixed).
    pub forward_threads: Vec<u64>,
    /// How often the tuner changed the forward pass's thread count.
    pub thread_changes: u64,
}

impl StageStats {
    pub(super) fn new(ring: usize) -> Self {
        let r = || LatencyRecorder::new(ring);
        Self {
            capture_to_receive: r(),
            receive: r(),
            queue: r(),
            forward: r(),
            forward_by_stage: (0..MAX_STAGES).map(|_| r()).collect(),
            post: r(),
            occlusion: r(),
            goapp: r(),
            publish: r(),
            end_to_end: r(),
            forward_threads: Vec::new(),
            thread_changes: 0,
        }
    }

    /// (name, summary) rows in pipeline order.
    pub fn rows(&self) -> Vec<(String, Summary)> {
        let mut v = vec![
            (
                "capture->receive".to_string(),
                self.capture_to_receive.summary(),
            ),
            ("receive (into the input)".into(), self.receive.summary()),
            ("queue".into(), self.queue.summary()),
            ("forward".into(), self.forward.summary()),
        ];
        for (k, r) in self.forward_by_stage.iter().enumerate() {
            if r.count() > 0 {
                v.push((format!("forward (stage {k})"), r.summary()));
            }
        }
        v.extend([
            ("post (total)".to_string(), self.post.summary()),
            ("occlusion mask".into(), self.occlusion.summary()),
            ("GOAPP".into(), self.goapp.summary()),
            ("publish".into(), self.publish.summary()),
            (
                "end to end (capture->publish)".into(),
                self.end_to_end.summary(),
            ),
        ]);
        v
    }
}

/// Everything measured over one run.
#[derive(Clone, Debug)]
pub struct PipelineReport {
    pub stats: StageStats,
    pub counters: CounterSnapshot,
    pub wall_s: f64,
    /// Process CPU seconds over the run (all threads, including candle's).
    pub cpu_s: f64,
    pub calib_us: [f64; MAX_STAGES],
    pub error: Option<String>,
}

impl PipelineReport {
    pub fn throughput_hz(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.counters.published as f64 / self.wall_s
        } else {
            0.0
        }
    }
    /// Average cores busy (CPU seconds / wall seconds).
    pub fn cpu_cores(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.cpu_s / self.wall_s
        } else {
            0.0
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        let rows: serde_json::Map<String, serde_json::Value> = self
            .stats
            .rows()
            .into_iter()
            .map(|(k, s)| (k, serde_json::to_value(s).unwrap_or_default()))
            .collect();
        serde_json::json!({
            "stages": rows,
            "counters": self.counters,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "cpu_cores": self.cpu_cores(),
            "throughput_hz": self.throughput_hz(),
            "calib_ms": self.calib_us.map(|v| v / 1000.0),
            "goapp_p99_over_p50": self.stats.goapp.summary().p99_over_p50(),
            "forward_threads": self.stats.forward_threads.iter().enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(i, n)| ((i + 1).to_string(), serde_json::json!(n)))
                .collect::<serde_json::Map<_, _>>(),
            "thread_changes": self.stats.thread_changes,
            "error": self.error,
        })
    }

    pub fn markdown(&self) -> String {
        let c = &self.counters;
        let mut s = crate::stats::markdown_table(&self.stats.rows());
        s.push_str(&format!(
            "\nframes: received {} published {} | dropped: superseded {} deadline {} error {} | \
             skipped at source {} lost upstream {} wrong size {} | camera restarts {} \
             resolution changes {}\n\
             rejected malformed: {} ({})\n\
             stages used: {:?} | throughput {:.2} Hz | CPU {:.2} cores | GOAPP p99/p50 {:.2}\n",
            c.received,
            c.published,
            c.dropped_superseded,
            c.dropped_deadline,
            c.dropped_error,
            c.skipped_at_source,
            c.lost_upstream,
            c.wrong_size,
            c.camera_restarts,
            c.resolution_changes,
            c.rejected.total(),
            c.rejected.counts(),
            c.per_stage,
            self.throughput_hz(),
            self.cpu_cores(),
            self.stats.goapp.summary().p99_over_p50(),
        ));
        if let Some(t) = self.threads_line() {
            s.push_str(&t);
            s.push('\n');
        }
        s
    }

    /// "forward threads: 2 x 140, 1 x 12 passes (3 changes)", where the count was tuned.
    fn threads_line(&self) -> Option<String> {
        let st = &self.stats;
        let used: Vec<String> = (1..=st.forward_threads.len())
            .rev()
            .filter(|&n| st.forward_threads[n - 1] > 0)
            .map(|n| format!("{n} x {}", st.forward_threads[n - 1]))
            .collect();
        (!used.is_empty()).then(|| {
            format!(
                "forward threads: {} passes ({} changes)",
                used.join(", "),
                st.thread_changes
            )
        })
    }
}
