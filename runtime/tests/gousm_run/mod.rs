//! What the tests that run `gousm run` as a separate process share: the process with its stub
//! model and stats file, and the wait until its pipeline publishes.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gousm_ipc::{DisparitySubscriber, FramePublisher, Wait};
use gousm_model::confidence::{ConfidenceParams, confidence_to_u8};
use gousm_runtime::model::StubModel;

/// The confidence `gousm run --stub-model` publishes in column `x` of a `w`-wide frame: the
/// stub's ramp, times the default occlusion factor where the mask is set, in 8 bits.
pub fn stub_confidence(x: usize, w: usize, masked: bool) -> u8 {
    let ramp = StubModel::confidence_at(x, w);
    let factor = ConfidenceParams::default().occluded_factor;
    confidence_to_u8(if masked { ramp * factor } else { ramp })
}

pub struct Run {
    child: Child,
    pub prefix: String,
    dir: std::path::PathBuf,
}

impl Run {
    pub fn start(tag: &str) -> Run {
        let prefix = format!("gousm-test-{tag}-{}", std::process::id());
        let dir = std::env::temp_dir().join(&prefix);
        std::fs::create_dir_all(&dir).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_gousm"))
            .args(["run", "--stub-model", "--quiet", "--camera-timeout", "30"])
            .args(["--service-prefix", &prefix])
            .args(["--stats-json", dir.join("stats.json").to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Run { child, prefix, dir }
    }

    /// SIGINT, wait, and return (stats JSON, stdout, stderr).
    pub fn finish(self) -> (serde_json::Value, String, String) {
        // SAFETY: kill(2) on our child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGINT);
        }
        let out = self.child.wait_with_output().unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        );
        assert!(out.status.success(), "gousm run failed: {stderr}");
        let stats =
            serde_json::from_str(&std::fs::read_to_string(self.dir.join("stats.json")).unwrap())
                .unwrap();
        let _ = std::fs::remove_dir_all(&self.dir);
        (stats, stdout, stderr)
    }
}

/// Sends valid frames until the runtime publishes a disparity (its pipeline is then receiving;
/// frames before that may have gone to its start-up probe). Returns the frames sent.
pub fn until_running(cam: &mut FramePublisher, out: &mut DisparitySubscriber) -> u64 {
    out.set_watchdog(Duration::from_secs(3600));
    let t = Instant::now();
    let mut sent = 0;
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "gousm run never published"
        );
        cam.publish_with(|h, l, _| l[0] = (h.frame_id % 256) as u8)
            .unwrap();
        sent += 1;
        if let Wait::Sample(_) = out.wait_latest(Duration::from_millis(20)).unwrap() {
            return sent;
        }
    }
}
