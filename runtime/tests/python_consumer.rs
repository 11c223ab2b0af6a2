//! The shipped Python consumer (`ipc/python/gousm_disparity.py`, on iceoryx2's PyPI bindings)
//! against a live `gousm run --stub-model` fed by a camera written here: it reads every sample's
//! disparity and confidence in place, bit for bit what a Rust subscriber reads, with the stub's
//! values. Runs when the interpreter (`$GOUSM_PYTHON`, else `python3`) imports `iceoryx2` 0.10;
//! otherwise it prints a `SKIP:` line and passes.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use gousm_ipc::{
    DisparitySubscriber, FrameGeometry, FramePublisher, ServiceNames, Wait, checksum, create_node,
};
use gousm_runtime::model::StubModel;

mod gousm_run;
use gousm_run::{Run, stub_confidence, until_running};

const CONSUMER: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../ipc/python/gousm_disparity.py"
);
const HANG: Duration = Duration::from_secs(60);
/// The pixel whose values the consumer prints.
const AT: (usize, usize) = (3, 1);

/// The interpreter, when it has the bindings in the crate's version; else why not.
fn python() -> Result<String, String> {
    let py = std::env::var("GOUSM_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = "import importlib.metadata as m, iceoryx2; print(m.version('iceoryx2'))";
    let out = Command::new(&py)
        .args(["-c", probe])
        .output()
        .map_err(|e| format!("{py}: {e}"))?;
    let version = String::from_utf8_lossy(&out.stdout).trim().to_string();
    match (out.status.success(), version.as_str()) {
        (true, "0.10.0") => Ok(py),
        (true, v) => Err(format!("{py} has iceoryx2 {v}, the consumer needs 0.10.0")),
        (false, _) => Err(format!(
            "{py} cannot import iceoryx2 (pip install iceoryx2==0.10.0)"
        )),
    }
}

/// Starts the consumer for `frames` frames and waits for its "ready"; its stdout lines follow.
fn start_consumer(py: &str, prefix: &str, frames: u32) -> (Child, mpsc::Receiver<String>) {
    let at = format!("{},{}", AT.0, AT.1);
    let mut child = Command::new(py)
        .args([CONSUMER, "--service-prefix", prefix, "--at", &at])
        .args(["--frames", &frames.to_string(), "--timeout-s", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn the Python consumer");
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for l in BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let first = rx.recv_timeout(HANG).expect("the consumer never got ready");
    assert_eq!(first, "ready");
    (child, rx)
}

/// `key=value` fields of one consumer line.
fn fields(line: &str) -> HashMap<&str, &str> {
    line.split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .collect()
}

/// What the Rust subscriber read of one sample: checksums of disparity and confidence, mask at AT.
type Seen = (u64, u64, bool);

#[test]
fn the_python_consumer_reads_disparity_and_confidence_in_place() {
    let py = match python() {
        Ok(p) => p,
        Err(why) => {
            // straight to the terminal: the test harness hides a passing test's prints
            let _ = writeln!(std::io::stderr(), "SKIP: Python consumer test: {why}");
            return;
        }
    };
    let run = Run::start("python");
    let names = ServiceNames::new(&run.prefix).unwrap();
    let (node, _) = create_node(&format!("python-camera-{}", std::process::id())).unwrap();
    let (w, h) = (64usize, 32usize);
    let mut cam =
        FramePublisher::new(&node, &names, FrameGeometry::rgb(w as u32, h as u32)).unwrap();
    let mut rust = DisparitySubscriber::new(&node, &names).unwrap();
    until_running(&mut cam, &mut rust);
    let frames = 5;
    let (mut consumer, lines) = start_consumer(&py, &run.prefix, frames);

    let mut seen: HashMap<u64, Seen> = HashMap::new();
    let t = Instant::now();
    let status = loop {
        if let Some(s) = consumer.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed() < HANG, "the Python consumer did not finish");
        cam.publish_with(|hd, l, _| l[0] = (hd.frame_id % 256) as u8)
            .unwrap();
        if let Wait::Sample(d) = rust.wait_latest(Duration::from_millis(20)).unwrap() {
            let n = d.width() * d.height();
            let conf = d.confidence().expect("gousm run publishes a confidence");
            let masked = d.mask()[AT.1 * d.width() + AT.0] != 0;
            let sums = (checksum(&d.payload()[..2 * n]), checksum(conf), masked);
            seen.insert(d.header().source_frame_id, sums);
        }
    };
    let _ = run.finish();
    assert!(status.success(), "the Python consumer failed: {status}");
    let got: Vec<String> = lines
        .try_iter()
        .filter(|l| l.starts_with("frame "))
        .collect();
    assert_eq!(got.len(), frames as usize, "{got:?}");
    let mut compared = 0;
    for line in &got {
        let f = fields(line);
        let id: u64 = f["id"].parse().unwrap();
        assert_eq!(
            (f["width"], f["height"], f["flags"]),
            ("64", "32", "7"),
            "{line}"
        );
        // the stub's disparity for this frame and its confidence ramp (halved if masked)
        let disp: f32 = f["disp_at"].parse().unwrap();
        assert_eq!(disp, StubModel::disparity_for((id % 256) as u8), "{line}");
        let conf: u8 = f["conf_at"].parse().unwrap();
        let either = [false, true].map(|m| stub_confidence(AT.0, w, m));
        assert!(either.contains(&conf), "{line}: not one of {either:?}");
        // bit for bit what the Rust subscriber read, where both saw the frame
        if let Some(&(d, c, masked)) = seen.get(&id) {
            assert_eq!(f["disp_fnv"], format!("{d:016x}"), "{line}");
            assert_eq!(f["conf_fnv"], format!("{c:016x}"), "{line}");
            assert_eq!(conf, stub_confidence(AT.0, w, masked), "{line}");
            compared += 1;
        }
    }
    assert!(
        compared > 0,
        "no frame seen by both consumers: {got:?} / {seen:?}"
    );
}
