//! `gousm-train validate`: the table it prints is the library's validation of the same weights on
//! the same held-out scenes, and a missing file is one line with a non-zero exit.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use gousm_model::net::{self, GousmConfig};
use gousm_train::{self as train, TrainConfig};

const SMALL: [&str; 10] = [
    "--set",
    "data.synth_val=2",
    "--set",
    "data.synth.width=64",
    "--set",
    "data.synth.height=32",
    "--set",
    "data.synth.max_disp=16.0",
    "--set",
    "data.synth.focal_px=40.0",
];

/// The stdout of a run that must have succeeded (else its stderr is the failure message).
fn succeeded(out: &Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A run that must have failed with exit code 1 and one line on stderr that names `needle`.
fn fails_in_one_line(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(needle), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

/// An empty folder `gousm-train-{tag}-PID` in the temp folder (what an earlier run left removed).
fn fresh_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gousm-train-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Random tiny-preset weights of `seed` saved at `w` (with their config beside them).
fn save_tiny(w: &Path, seed: u64) -> (net::Gousm, GousmConfig) {
    let cfg = GousmConfig::tiny();
    let (model, vm) = net::build(&cfg, seed, &candle_core::Device::Cpu).unwrap();
    net::save(w, &vm, &cfg).unwrap();
    (model, cfg)
}

/// The tensors of a safetensors file, by name.
fn tensors(w: &Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(w, &candle_core::Device::Cpu).unwrap()
}

/// The sum of `|a - b|` over all elements.
fn abs_diff_sum(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    let d = (a - b).unwrap().abs().unwrap().sum_all().unwrap();
    d.to_scalar::<f32>().unwrap()
}

#[test]
fn validate_prints_the_library_validation() {
    let dir = fresh_dir("cli");
    let w = dir.join("tiny.safetensors");
    let (model, _) = save_tiny(&w, 3);

    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .arg("validate")
        .args(SMALL)
        .args(["--weights", w.to_str().unwrap(), "--regions"])
        .output()
        .unwrap();
    let stdout = succeeded(&out);

    // The same validation through the library, with the same config.
    let mut tc = TrainConfig::default();
    tc.data.synth_val = 2;
    tc.data.synth.width = 64;
    tc.data.synth.height = 32;
    tc.data.synth.max_disp = 16.0;
    tc.data.synth.focal_px = 40.0;
    let (_, val) = train::datasets(&tc).unwrap();
    let v = train::validate(
        &model,
        tc.last_stage,
        &val.unwrap(),
        tc.data.val_max,
        tc.goapp_neighbours,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let cell = |row: &str, col: usize| -> f64 {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {row} |")))
            .unwrap_or_else(|| panic!("no row {row}: {stdout}"));
        line.split('|')
            .nth(col + 1)
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    // columns: 5 = D1-all %, 9 = EPE all, 11 = EPE occ
    assert!(
        (cell("network", 5) - v.plain.all.d1 * 100.0).abs() < 1e-3,
        "{stdout}"
    );
    assert!(
        (cell("network", 9) - v.plain.all.epe).abs() < 1e-3,
        "{stdout}"
    );
    assert!(
        (cell("+ GOAPP", 11) - v.goapp.occ.epe).abs() < 1e-3,
        "{stdout}"
    );
    // --regions splits the same outliers: its regions' points add up to the same D1-all.
    let region_points: f64 = [
        "out of view",
        "occluded",
        "depth edge",
        "textureless",
        "interior",
    ]
    .iter()
    .map(|r| cell(r, 3))
    .sum();
    assert!(
        (region_points - v.plain.all.d1 * 100.0).abs() < 0.03,
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn validate_without_weights_is_one_line() {
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(["validate", "--weights", "/nonexistent/w.safetensors"])
        .output()
        .unwrap();
    fails_in_one_line(&out, "/nonexistent/w.json");
}

/// A small training run's arguments: tiny network on 96x48 scenes, a checkpoint every 3 steps.
fn small_run_args(out: &Path, steps: usize) -> Vec<String> {
    let mut a: Vec<String> = [
        "--preset",
        "tiny",
        "--epochs",
        "2",
        "--crop",
        "64x32",
        "--no-progress",
        "--set",
        "checkpoint_every=3",
        "--set",
        "data.synth_train=3",
        "--set",
        "data.synth.width=96",
        "--set",
        "data.synth.height=48",
        "--set",
        "data.synth.max_disp=16.0",
        "--set",
        "data.synth.focal_px=60.0",
        "--set",
        "data.val=\"\"",
        "--set",
        "loss.k=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(["--steps-per-epoch".into(), steps.to_string()]);
    a.extend(["--out".into(), out.display().to_string()]);
    a
}

fn global_step(run: &Path) -> Option<u64> {
    let s = std::fs::read_to_string(run.join("checkpoint").join("state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&s).ok()?;
    v["global_step"].as_u64()
}

/// Starts `cmd`, waits until the run's checkpoint is past `after` steps (or the process ends),
/// then kills it with SIGKILL. Returns the step of the checkpoint it left.
fn run_and_kill(mut cmd: Command, run: &Path, after: u64) -> u64 {
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if global_step(run).is_some_and(|g| g > after)
            || t0.elapsed() > std::time::Duration::from_secs(300)
        {
            child.kill().unwrap();
            child.wait().unwrap();
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    global_step(run).expect("a checkpoint was written")
}

#[test]
fn resume_continues_the_same_run_folder_after_kills() {
    // A run killed mid-epoch, then resumed twice by its folder alone (no --out), each resume
    // killed again: every resume must continue from the checkpoint the previous one left, in the
    // same folder, and the last one finishes the run. Nothing is written to ./runs/train.
    let dir = fresh_dir("resume");
    let run = dir.join("run");
    let bin = env!("CARGO_BIN_EXE_gousm-train");
    let mut first = Command::new(bin);
    first.current_dir(&dir).args(small_run_args(&run, 150));
    let g1 = run_and_kill(first, &run, 0);
    assert!(g1 >= 3, "{g1}");
    let mut second = Command::new(bin);
    second
        .current_dir(&dir)
        .args(["--resume", run.to_str().unwrap(), "--no-progress"]);
    let g2 = run_and_kill(second, &run, g1);
    assert!(
        g2 > g1,
        "the resumed run did not advance its own checkpoint: {g1} -> {g2}"
    );
    // A time limit the run has already used up is refused before any work, the checkpoint
    // untouched (the limit counts the whole run's training time; 100 s are written in).
    let state_path = run.join("checkpoint/state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["train_seconds"] = 100.0.into();
    std::fs::write(&state_path, serde_json::to_string(&state).unwrap()).unwrap();
    let out = Command::new(bin)
        .current_dir(&dir)
        .args(["--resume", run.to_str().unwrap(), "--no-progress"])
        .args(["--time-limit", "60"])
        .output()
        .unwrap();
    fails_in_one_line(&out, "has trained 100 s already");
    assert_eq!(global_step(&run), Some(g2));
    let out = Command::new(bin)
        .current_dir(&dir)
        .args(["--resume", run.to_str().unwrap(), "--no-progress"])
        .output()
        .unwrap();
    succeeded(&out);
    assert_eq!(global_step(&run), Some(300));
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap())
            .unwrap();
    assert_eq!(state["epoch"], 2);
    assert!(!dir.join("runs").exists(), "checkpoints went to ./runs");
    std::fs::remove_dir_all(&dir).ok();
}

/// `n` small synthetic pairs (96x48, seeds 40..) as an unlabelled `left/` + `right/` folder.
fn write_pairs(dir: &Path, n: u64) {
    let synth = gousm_model::synth::SynthConfig {
        width: 96,
        height: 48,
        focal_px: 60.0,
        max_disp: 16.0,
        clutter: 3,
        ..Default::default()
    };
    for i in 0..n {
        let s = gousm_model::synth::render_pair(&synth, 40 + i);
        for (side, img) in [("left", &s.left), ("right", &s.right)] {
            std::fs::create_dir_all(dir.join(side)).unwrap();
            img.save(dir.join(side).join(format!("{i}.png"))).unwrap();
        }
    }
}

/// A fresh folder `gousm-train-{tag}-PID` with `n` pairs in `pairs/` and random tiny weights
/// (seed 5) in `from.safetensors`: what `finetune` and `adapt-bn` start from. Returns the folder,
/// the weights' config and their path.
fn pairs_and_tiny_weights(tag: &str, n: u64) -> (PathBuf, GousmConfig, PathBuf) {
    let dir = fresh_dir(tag);
    write_pairs(&dir.join("pairs"), n);
    let w = dir.join("from.safetensors");
    let (_, cfg) = save_tiny(&w, 5);
    (dir, cfg, w)
}

/// `gousm-train SUB --from W --data DIR/pairs`, to extend with the flags of a test.
fn from_weights_on_pairs(sub: &str, w: &Path, dir: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gousm-train"));
    cmd.args([sub, "--from", w.to_str().unwrap()])
        .args(["--data", dir.join("pairs").to_str().unwrap()]);
    cmd
}

#[test]
fn finetune_adapts_given_weights_on_unlabelled_pairs() {
    let (dir, cfg, w) = pairs_and_tiny_weights("finetune", 2);
    let adapted = dir.join("adapted.safetensors");
    let out = from_weights_on_pairs("finetune", &w, &dir)
        .args(["--out", dir.join("run").to_str().unwrap()])
        .args(["--epochs", "2", "--steps-per-epoch", "2", "--crop", "64x32"])
        .args(["--set", "loss.k=2", "--no-progress"])
        // Two replayed scenes of the default world, at this test's small size.
        .args(["--replay", "2", "--set", "data.synth_rigs=[]"])
        .args([
            "--set",
            "data.synth.width=96",
            "--set",
            "data.synth.height=48",
        ])
        .args([
            "--set",
            "data.synth.focal_px=60.0",
            "--set",
            "data.synth.max_disp=16.0",
        ])
        .args(["--export", adapted.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // The synthetic world is replayed beside the pairs (2 scenes, the 2 pairs once each).
    assert!(
        err.contains("synthetic 2 scenes") && err.contains("(2 pairs) (4 samples)"),
        "no replay in the training set: {err}"
    );
    assert!(
        err.contains("GOAT masks"),
        "no GOAT mask update in epoch 2: {err}"
    );
    assert_eq!(net::load_config(&net::config_path(&adapted)).unwrap(), cfg);
    let (a, b) = (tensors(&w), tensors(&adapted));
    let changed = a.iter().any(|(k, t)| abs_diff_sum(t, &b[k]) > 0.0);
    assert!(changed, "finetuning left the weights unchanged");

    // a folder without pairs is one line naming it
    std::fs::create_dir_all(dir.join("empty/left")).unwrap();
    std::fs::create_dir_all(dir.join("empty/right")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(["finetune", "--data", dir.join("empty").to_str().unwrap()])
        .args(["--out", dir.join("run2").to_str().unwrap()])
        .output()
        .unwrap();
    fails_in_one_line(&out, "empty");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn adapt_bn_moves_only_the_batch_norm_statistics() {
    let (dir, cfg, w) = pairs_and_tiny_weights("adapt-bn", 1);
    let adapted = dir.join("adapted.safetensors");
    let out = from_weights_on_pairs("adapt-bn", &w, &dir)
        .args(["--crops", "3", "--crop", "64x32"])
        .args(["--out", adapted.to_str().unwrap()])
        .output()
        .unwrap();
    succeeded(&out);
    // The output normalises by the statistics it re-estimated (the input by each frame's own).
    assert_eq!(cfg.norm_stats, net::NormStats::Batch);
    let want = GousmConfig {
        norm_stats: net::NormStats::Running,
        ..cfg.clone()
    };
    assert_eq!(net::load_config(&net::config_path(&adapted)).unwrap(), want);
    let (a, b) = (tensors(&w), tensors(&adapted));
    assert_eq!(a.len(), b.len());
    let (mut stats, mut moved) = (0, 0);
    for (k, t) in &a {
        let d = abs_diff_sum(t, &b[k]);
        if k.ends_with("running_mean") || k.ends_with("running_var") {
            stats += 1;
            moved += usize::from(d > 0.0);
        } else {
            assert_eq!(d, 0.0, "{k} changed");
        }
    }
    assert!(
        stats > 0 && moved == stats,
        "{moved} of {stats} statistics moved"
    );
    // a bad crop is one line
    let out = from_weights_on_pairs("adapt-bn", &w, &dir)
        .args(["--crop", "64by32", "--out", adapted.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--crop 64by32") && err.trim().lines().count() == 1,
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ablation_over_seeds_reports_each_seed_and_the_spread() {
    let dir = std::env::temp_dir().join(format!("gousm-train-ablation-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(["ablation", "--preset", "tiny", "--epochs", "2"])
        .args([
            "--steps-per-epoch",
            "2",
            "--crop",
            "48x24",
            "--seeds",
            "4,5",
        ])
        .args(SMALL)
        .args([
            "--set",
            "data.synth_train=2",
            "--set",
            "loss.k=2",
            "--no-progress",
        ])
        .args(["--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = succeeded(&out);
    assert!(stdout.contains("over 2 seeds"), "{stdout}");
    assert!(
        stdout.contains("### Seed 4") && stdout.contains("### Seed 5"),
        "{stdout}"
    );
    assert_eq!(
        stdout.matches("| GOAT+GOAPP (GOUSM) |").count(),
        3,
        "{stdout}"
    );
    assert!(dir.join("seed-4/goat/checkpoint/state.json").is_file());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn preset_may_be_a_network_json() {
    // A network that is no preset (tiny with a wider conv3), given as the JSON written beside
    // weights: the run trains exactly that network; a JSON that is not a network is one line.
    let dir = fresh_dir("preset-json");
    let mut cfg = GousmConfig::tiny();
    cfg.name = "tiny-wider".into();
    cfg.feat_channels[2] = 6;
    let json = dir.join("tiny-wider.json");
    std::fs::write(&json, serde_json::to_string(&cfg).unwrap()).unwrap();
    let run = dir.join("run");
    let mut args = small_run_args(&run, 2);
    let at = args.iter().position(|a| a == "tiny").unwrap();
    args[at] = json.display().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(&args)
        .output()
        .unwrap();
    succeeded(&out);
    let trained = net::load_config(&run.join("checkpoint/weights.json")).unwrap();
    assert_eq!(trained, cfg);
    let w = tensors(&run.join("checkpoint/weights.safetensors"));
    let conv3 = w
        .iter()
        .find(|(n, t)| n.ends_with(".weight") && t.dims().first() == Some(&6))
        .map(|(n, _)| n.clone());
    assert!(
        conv3.is_some(),
        "no 6-channel convolution in the trained weights"
    );

    let bad = dir.join("bad.json");
    std::fs::write(&bad, "{\"name\": \"x\"}").unwrap();
    let mut args = small_run_args(&dir.join("run2"), 2);
    args[at] = bad.display().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(&args)
        .output()
        .unwrap();
    fails_in_one_line(&out, "bad.json");
    std::fs::remove_dir_all(&dir).ok();
}

/// `dir/left/a.png` and `dir/right/a.png`: a folder of one pair.
fn one_pair_folder(dir: &Path, left: &image::RgbImage, right: &image::RgbImage) {
    for (side, img) in [("left", left), ("right", right)] {
        std::fs::create_dir_all(dir.join(side)).unwrap();
        img.save(dir.join(side).join("a.png")).unwrap();
    }
}

/// A `preset` run on two 32x16 synthetic scenes and the pairs of `folder`, each `repeat` times
/// per pass, without validation.
fn two_scenes_and(folder: &Path, repeat: usize, preset: &str) -> TrainConfig {
    let mut tc = TrainConfig {
        preset: preset.into(),
        ..Default::default()
    };
    tc.data.synth_train = 2;
    tc.data.synth.width = 32;
    tc.data.synth.height = 16;
    tc.data.synth.max_disp = 8.0;
    tc.data.val = String::new();
    tc.data.extra_train = vec![folder.to_str().unwrap().to_string()];
    tc.data.extra_repeat = repeat;
    tc
}

#[test]
fn extra_scales_add_each_real_folder_once_per_factor() {
    // Two synthetic scenes, then the one-pair folder at x1 and x2, each 3 times per pass.
    let dir = fresh_dir("scales");
    let img = image::RgbImage::from_fn(20, 10, |x, y| {
        image::Rgb([(x * 12) as u8, (y * 25) as u8, 3])
    });
    one_pair_folder(&dir, &img, &img);
    let mut tc = two_scenes_and(&dir, 3, "edge");
    tc.data.extra_scales = vec![1.0, 2.0];
    let (set, _) = train::datasets(&tc).unwrap();
    assert_eq!(set.len(), 2 + 2 * 3);
    assert!(set.name.contains(" at x2 x3"), "{}", set.name);
    let size = |i: usize| set.get(i).unwrap().left.dimensions();
    assert_eq!(
        [size(2), size(4), size(5), size(7)],
        [(20, 10), (20, 10), (40, 20), (40, 20)]
    );
    tc.data.extra_scales.clear();
    let e = train::datasets(&tc).unwrap_err().to_string();
    assert!(e.contains("data.extra_scales"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn goat_masks_of_a_repeated_pair_are_its_own_prediction_in_every_repetition() {
    // Two synthetic scenes and one real-style pair repeated 3 times: every repetition's stored
    // mask (both orientations) is the occlusion mask of the network's prediction of that pair.
    use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
    let dir = fresh_dir("masks");
    let scene =
        gousm_model::synth::render_pair(&gousm_model::synth::SynthConfig::sized(48, 24), 77);
    one_pair_folder(&dir, &scene.left, &scene.right);
    let mut t = train::Trainer::new(two_scenes_and(&dir, 3, "tiny"), &dir.join("run")).unwrap();
    t.update_masks(1).unwrap();
    for flipped in [false, true] {
        let (l, r) = if flipped {
            gousm_train::data::flip_pair(&scene.left, &scene.right)
        } else {
            (scene.left.clone(), scene.right.clone())
        };
        let d = t.predict(&l, &r).unwrap();
        let mut want = gousm_model::Mask::new(d.width, d.height);
        occlusion_mask(&d, &OcclusionParams::default(), &mut want);
        for i in 2..5 {
            let got = t.masks.get(i, flipped).unwrap();
            assert_eq!(got.data, want.data, "repetition {i}, flipped {flipped}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
