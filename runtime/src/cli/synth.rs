//! `gousm synth`: render synthetic stereo pairs with exact ground truth to a folder, or print the
//! paper's Table 1 (Sec 3.2) statistics over such pairs. The world is `gousm_model::synth`.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use gousm_model::io;
use gousm_model::synth::{self, Drive, StereoSample, SynthConfig};

const AFTER_HELP: &str = "\
The world: a ray-cast street (road, poles, vehicles, buildings, slanted planes, spheres, sky) \
with exact left ground truth; with \"indoor\": P in a --config file, a share P of the pairs are \
rooms instead (textureless walls and ceilings at finite depth, furniture, no sky).

Writes, for pair NNNNNN = 000000, 000001, ...:
  DIR/left/NNNNNN.png   left RGB
  DIR/right/NNNNNN.png  right RGB (with gain / vignetting / noise unless --clean)
  DIR/disp/NNNNNN.png   left disparity, KITTI 16-bit PNG (value = d*256, 0 = sky / no value)
  DIR/occ/NNNNNN.png    occlusion mask, 8-bit PNG (255 = hidden from or outside the right view)
  DIR/calib.json        focal_px, baseline_m, image size, seed and the full rig config

Rig: rectified, right camera at +baseline on x, principal point at the image centre. Pair i \
is the independent scene of seed S+i; with --drive, file i is frame --first + i of the drive \
of seed S (the rig moving --speed metres per frame).

With --table1, nothing is written: prints the paper's Table 1 (occluded share of the area and \
L1 reconstruction error of the right image warped with the GT disparity, occluded vs \
non-occluded) over --count pairs as a Markdown table.

Examples:
  gousm synth --out data/synth --count 200
  gousm synth --out data/drive --count 100 --drive --width 1242 --height 375
  gousm synth --table1 --count 200 [--clean]";

#[derive(clap::Args, Debug)]
// `after_help`, not `long_about`: the subcommand's doc line in main.rs replaces the about texts.
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR", required_unless_present = "table1")]
    pub out: Option<PathBuf>,
    /// Number of pairs (or drive frames) to render.
    #[arg(long, value_name = "N")]
    pub count: usize,
    /// Image width in pixels [default: 640, or the --config value]. Without --config, focal
    /// length and max disparity scale with it (unless given), keeping the KITTI-like field of view.
    #[arg(long, value_name = "W")]
    pub width: Option<usize>,
    /// Image height in pixels [default: 192].
    #[arg(long, value_name = "H")]
    pub height: Option<usize>,
    /// Seed of the first pair; pair i uses seed S+i (with --drive: the drive's seed).
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Focal length in pixels [default: 370 at width 640, scaled with --width].
    #[arg(long, allow_negative_numbers = true, value_name = "PX")]
    pub focal: Option<f32>,
    /// Baseline in metres [default: 0.54].
    #[arg(long, allow_negative_numbers = true, value_name = "M")]
    pub baseline: Option<f32>,
    /// Largest disparity in pixels: the world is cut at depth focal*baseline/max-disp [default:
    /// 128 at width 640, scaled with --width].
    #[arg(long, allow_negative_numbers = true, value_name = "PX")]
    pub max_disp: Option<f32>,
    /// Colour supersampling per axis, 1-8 (ground truth always from the pixel centre) [default: 1].
    #[arg(long, value_name = "K")]
    pub supersample: Option<u32>,
    /// No photometric nuisance on the right view (no gain jitter, vignetting or noise).
    #[arg(long)]
    pub clean: bool,
    /// Consecutive frames of one forward drive instead of independent scenes.
    #[arg(long)]
    pub drive: bool,
    /// Drive: index of the first frame written.
    #[arg(long, value_name = "I", default_value_t = 0)]
    pub first: u64,
    /// Drive: metres per frame [default: 1.0].
    #[arg(long, allow_negative_numbers = true, value_name = "M")]
    pub speed: Option<f32>,
    /// Start from this rig config (JSON, as in the "config" field of calib.json); flags override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print the paper's Table 1 over --count pairs instead of writing files.
    #[arg(long)]
    pub table1: bool,
}

fn config_from(args: &Args) -> anyhow::Result<SynthConfig> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read", p.display()))?;
            serde_json::from_str::<SynthConfig>(&text)
                .with_context(|| format!("{}: not a synth config (JSON)", p.display()))?
        }
        None => SynthConfig::default(),
    };
    if let Some(v) = args.width {
        // Without a config file, a new width keeps the default field of view and depth range.
        if args.config.is_none() {
            cfg.focal_px = cfg.focal_px * v as f32 / cfg.width as f32;
            cfg.max_disp = cfg.max_disp * v as f32 / cfg.width as f32;
        }
        cfg.width = v;
    }
    cfg.height = args.height.unwrap_or(cfg.height);
    cfg.focal_px = args.focal.unwrap_or(cfg.focal_px);
    cfg.baseline_m = args.baseline.unwrap_or(cfg.baseline_m);
    cfg.max_disp = args.max_disp.unwrap_or(cfg.max_disp);
    cfg.supersample = args.supersample.unwrap_or(cfg.supersample);
    cfg.drive_speed_m = args.speed.unwrap_or(cfg.drive_speed_m);
    if args.clean {
        cfg = cfg.without_nuisance();
    }
    cfg.validate()?;
    Ok(cfg)
}

fn make_dir(p: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(p)
        .with_context(|| format!("{}: cannot create the output folder", p.display()))
}

fn write_sample(out: &Path, name: &str, s: &StereoSample) -> anyhow::Result<()> {
    let file = |sub: &str| out.join(sub).join(format!("{name}.png"));
    io::write_rgb(file("left"), &s.left)?;
    io::write_rgb(file("right"), &s.right)?;
    io::write_disparity_png(file("disp"), &s.disparity)?;
    io::write_mask_png(file("occ"), &s.occlusion)?;
    Ok(())
}

/// DIR/calib.json (f32 fields so that 0.54 stays 0.54 in the file).
#[derive(serde::Serialize)]
struct Calib {
    focal_px: f32,
    baseline_m: f32,
    width: usize,
    height: usize,
    cx: f32,
    cy: f32,
    max_disp: f32,
    seed: u64,
    drive: bool,
    first: u64,
    count: usize,
    config: SynthConfig,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.count == 0 {
        bail!("--count 0: nothing to render (give at least 1)");
    }
    let cfg = config_from(&args)?;
    if args.table1 {
        let t = synth::table1(&cfg, args.seed, args.count);
        println!(
            "Table 1 on {} synthetic pairs (seeds {}..{}, {}x{}, f = {} px, B = {} m, max disp {}, {}):\n",
            t.pairs,
            args.seed,
            args.seed + args.count as u64 - 1,
            cfg.width,
            cfg.height,
            cfg.focal_px,
            cfg.baseline_m,
            cfg.max_disp,
            if args.clean {
                "clean right view"
            } else {
                "right-view nuisance on"
            }
        );
        print!("{}", t.to_markdown());
        let all = t.occluded.pixels + t.non_occluded.pixels + t.no_gt;
        println!(
            "\nSky (no GT, left out): {:.2}% of all pixels.",
            100.0 * t.no_gt as f64 / all.max(1) as f64
        );
        return Ok(());
    }
    let Some(out) = args.out.as_deref() else {
        bail!("--out DIR is required (or --table1)");
    };
    for sub in ["left", "right", "disp", "occ"] {
        make_dir(&out.join(sub))?;
    }
    let calib = Calib {
        focal_px: cfg.focal_px,
        baseline_m: cfg.baseline_m,
        width: cfg.width,
        height: cfg.height,
        cx: (cfg.width as f32 - 1.0) / 2.0,
        cy: (cfg.height as f32 - 1.0) / 2.0,
        max_disp: cfg.max_disp,
        seed: args.seed,
        drive: args.drive,
        first: if args.drive { args.first } else { 0 },
        count: args.count,
        config: cfg.clone(),
    };
    let calib_path = out.join("calib.json");
    std::fs::write(&calib_path, serde_json::to_string_pretty(&calib)? + "\n")
        .with_context(|| format!("{}: cannot write", calib_path.display()))?;
    let drive = args.drive.then(|| Drive::new(cfg.clone(), args.seed));
    let (mut occ, mut valid) = (0u64, 0u64);
    let mut render_ms = Vec::with_capacity(args.count);
    for i in 0..args.count as u64 {
        let t0 = std::time::Instant::now();
        let s = match &drive {
            Some(d) => d.frame(args.first + i),
            None => synth::render_pair(&cfg, args.seed.wrapping_add(i)),
        };
        render_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        occ += s.occlusion.data.iter().filter(|&&m| m != 0).count() as u64;
        valid += s.disparity.data.iter().filter(|&&d| d > 0.0).count() as u64;
        write_sample(out, &format!("{i:06}"), &s)?;
    }
    render_ms.sort_by(f64::total_cmp);
    println!(
        "{}: {} {} ({}x{}, f = {} px, B = {} m), {:.1}% of GT pixels occluded or left-exclusive, \
         render median {:.1} ms per pair (wall clock, PNG writing excluded)",
        out.display(),
        args.count,
        if args.drive { "drive frames" } else { "pairs" },
        cfg.width,
        cfg.height,
        cfg.focal_px,
        cfg.baseline_m,
        100.0 * occ as f64 / valid.max(1) as f64,
        render_ms[render_ms.len() / 2]
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn parse(a: &[&str]) -> Args {
        Cli::try_parse_from(std::iter::once("synth").chain(a.iter().copied()))
            .unwrap()
            .args
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gousm-synth-cli-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn err_line(a: &[&str]) -> String {
        let e = run(parse(a)).unwrap_err();
        let s = format!("{e:#}");
        assert_eq!(s.lines().count(), 1, "{s}");
        s
    }

    /// [`err_line`] of one pair into `out` from the rig config `config`.
    fn config_err_line(out: &str, config: &Path) -> String {
        err_line(&[
            "--out",
            out,
            "--count",
            "1",
            "--config",
            config.to_str().unwrap(),
        ])
    }

    /// The `calib.json` that a run wrote into `d`, and the rig config it holds.
    fn read_calib(d: &Path) -> (serde_json::Value, SynthConfig) {
        let calib: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("calib.json")).unwrap()).unwrap();
        let cfg = serde_json::from_value(calib["config"].clone()).unwrap();
        (calib, cfg)
    }

    #[test]
    fn help_is_consistent() {
        Cli::command().debug_assert();
        let help = Cli::command().render_long_help().to_string();
        assert!(help.contains("KITTI 16-bit") && help.contains("--table1"));
    }

    #[test]
    fn writes_pairs_that_read_back_as_the_rendered_ground_truth() {
        let d = tmp("pairs");
        let ds = d.to_str().unwrap();
        run(parse(&[
            "--out", ds, "--count", "2", "--width", "64", "--height", "32", "--seed", "4",
        ]))
        .unwrap();
        let (calib, cfg) = read_calib(&d);
        // Width 64 of 640: the default focal length scales with it (same field of view).
        assert_eq!(calib["focal_px"].as_f64(), Some(37.0));
        assert_eq!(calib["width"].as_u64(), Some(64));
        for i in 0..2u64 {
            let s = synth::render_pair(&cfg, 4 + i);
            let name = format!("{i:06}.png");
            let disp = io::read_disparity(d.join("disp").join(&name)).unwrap();
            for (a, b) in disp.data.iter().zip(&s.disparity.data) {
                assert!((a - b).abs() <= 0.5 / 256.0 + 1e-6, "{a} {b}");
            }
            assert_eq!(
                io::read_mask_png(d.join("occ").join(&name)).unwrap(),
                s.occlusion
            );
            assert_eq!(io::read_rgb(d.join("left").join(&name)).unwrap(), s.left);
            assert_eq!(io::read_rgb(d.join("right").join(&name)).unwrap(), s.right);
        }
        assert!(!d.join("left").join("000002.png").exists());
        // The written config reproduces the run.
        let d2 = tmp("pairs-again");
        let cfg_path = d.join("config.json");
        std::fs::write(&cfg_path, calib["config"].to_string()).unwrap();
        run(parse(&[
            "--out",
            d2.to_str().unwrap(),
            "--count",
            "1",
            "--seed",
            "4",
            "--config",
            cfg_path.to_str().unwrap(),
        ]))
        .unwrap();
        assert_eq!(
            std::fs::read(d2.join("disp/000000.png")).unwrap(),
            std::fs::read(d.join("disp/000000.png")).unwrap()
        );
        let _ = std::fs::remove_dir_all(&d);
        let _ = std::fs::remove_dir_all(&d2);
    }

    #[test]
    fn drive_mode_writes_the_requested_frames() {
        let d = tmp("drive");
        let a = [
            "--count", "2", "--width", "48", "--height", "24", "--drive", "--first", "10",
            "--clean",
        ];
        let mut full = vec!["--out", d.to_str().unwrap()];
        full.extend(a);
        run(parse(&full)).unwrap();
        let (_, cfg) = read_calib(&d);
        assert_eq!(
            (cfg.width, cfg.focal_px, cfg.right_noise),
            (48, 370.0 * 48.0 / 640.0, 0.0)
        );
        let f11 = Drive::new(cfg, 0).frame(11);
        assert_eq!(io::read_rgb(d.join("left/000001.png")).unwrap(), f11.left);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn table1_mode_runs() {
        run(parse(&[
            "--table1", "--count", "1", "--width", "48", "--height", "24",
        ]))
        .unwrap();
    }

    #[test]
    fn user_mistakes_get_one_line() {
        let d = tmp("bad");
        let ds = d.to_str().unwrap();
        assert!(err_line(&["--out", ds, "--count", "0"]).contains("--count 0"));
        assert!(err_line(&["--out", ds, "--count", "1", "--width", "0"]).contains("width"));
        assert!(err_line(&["--out", ds, "--count", "1", "--height", "0"]).contains("height"));
        assert!(err_line(&["--out", ds, "--count", "1", "--focal", "-3"]).contains("focal_px"));
        assert!(
            err_line(&["--out", ds, "--count", "1", "--supersample", "9"]).contains("supersample")
        );
        // An output folder below a regular file cannot be created.
        std::fs::create_dir_all(&d).unwrap();
        let file = d.join("plain-file");
        std::fs::write(&file, b"x").unwrap();
        let under = file.join("out");
        let e = err_line(&[
            "--out",
            under.to_str().unwrap(),
            "--count",
            "1",
            "--width",
            "8",
            "--height",
            "8",
        ]);
        assert!(
            e.contains("plain-file") && e.contains("cannot create"),
            "{e}"
        );
        let e = config_err_line(ds, &file);
        assert!(e.contains("not a synth config"), "{e}");
        let e = config_err_line(ds, &d.join("missing.json"));
        assert!(e.contains("missing.json"), "{e}");
        // Missing --out (without --table1) is a clap usage error, not a panic.
        assert!(Cli::try_parse_from(["synth", "--count", "1"]).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
