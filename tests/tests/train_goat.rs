//! GOAT training end to end on tiny synthetic data: a two-epoch run updates the occlusion
//! masks before epoch 2, writes an atomic checkpoint that resumes to the same weights as an
//! uninterrupted run, the NaN guard keeps the last good checkpoint, and the loss falls.

use std::path::PathBuf;

use gousm_model::synth::SynthConfig;
use gousm_train::goat::MaskMode;
use gousm_train::{Event, TrainConfig, Trainer, find_checkpoint};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gousm-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tiny_cfg() -> TrainConfig {
    let mut c = TrainConfig {
        preset: "tiny".into(),
        epochs: 2,
        steps_per_epoch: 3,
        crop: [48, 24],
        mask_mode: MaskMode::Goat,
        ..TrainConfig::default()
    };
    c.data.synth = SynthConfig {
        width: 64,
        height: 32,
        focal_px: 40.0,
        max_disp: 16.0,
        clutter: 3,
        ..SynthConfig::default()
    };
    c.data.synth_train = 3;
    c.data.synth_val = 2;
    c.loss.k = 2;
    c
}

/// [`tiny_cfg`] for one epoch.
fn one_epoch_cfg() -> TrainConfig {
    TrainConfig {
        epochs: 1,
        ..tiny_cfg()
    }
}

/// [`tiny_cfg`] for `epochs` epochs, the first `supervised_epochs` of them supervised pretraining.
fn pretraining_cfg(epochs: usize, supervised_epochs: usize) -> TrainConfig {
    let mut c = tiny_cfg();
    c.epochs = epochs;
    c.supervised_epochs = supervised_epochs;
    c.supervised = true;
    c
}

fn weights(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    let data = t.varmap.data().lock().unwrap();
    let mut v: Vec<(String, Vec<f32>)> = data
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            )
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn two_epoch_goat_run_updates_masks_checkpoints_and_resumes() {
    let dir = tmp("goat");
    let mut t = Trainer::new(tiny_cfg(), &dir).unwrap();
    let mut mask_updates = Vec::new();
    let mut losses = Vec::new();
    let mut vals = 0;
    t.run(&mut |e| match e {
        Event::MasksUpdated {
            epoch,
            samples,
            masked_fraction,
            ..
        } => mask_updates.push((epoch, samples, masked_fraction)),
        Event::Step { parts, .. } => losses.push(parts.total),
        Event::Validation { plain, .. } => {
            assert!(plain.all.epe.is_finite() && plain.all.n > 0);
            vals += 1
        }
        _ => {}
    })
    .unwrap();
    // Alg 1: no masks for epoch 1; masks of all 3 samples x 2 orientations (flip on) before epoch 2
    assert_eq!(mask_updates.len(), 1);
    assert_eq!((mask_updates[0].0, mask_updates[0].1), (2, 6));
    assert!((0.0..1.0).contains(&mask_updates[0].2));
    assert_eq!(losses.len(), 6);
    assert!(losses.iter().all(|l| l.is_finite()));
    assert_eq!(vals, 2);
    let ck = find_checkpoint(&dir).unwrap();
    for f in [
        "weights.safetensors",
        "weights.json",
        "optim.safetensors",
        "masks.safetensors",
        "state.json",
    ] {
        assert!(ck.join(f).is_file(), "{f}");
    }
    assert!(!dir.join("checkpoint.tmp").exists() && !dir.join("checkpoint.old").exists());

    // resume from the epoch-1 state: a fresh run stopped after epoch 1 then resumed to epoch 2
    // must end with the same weights (deterministic by seed).
    let dir2 = tmp("goat-resume");
    let c1 = one_epoch_cfg();
    let mut a = Trainer::new(c1, &dir2).unwrap();
    a.run(&mut |_| {}).unwrap();
    let mut b = Trainer::resume(&dir2, None, Some(2)).unwrap();
    assert_eq!(b.state.epoch, 1);
    b.run(&mut |_| {}).unwrap();
    assert_eq!(b.state.epoch, 2);
    let (wa, wb) = (weights(&t), weights(&b));
    assert_eq!(wa.len(), wb.len());
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        assert_eq!(va, vb, "{na} differs after resume");
    }
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&dir2).ok();
}

#[test]
fn non_finite_loss_stops_and_keeps_the_last_good_checkpoint() {
    let dir = tmp("nan");
    let mut c = one_epoch_cfg();
    c.mask_mode = MaskMode::None;
    c.data.val = String::new();
    let mut t = Trainer::new(c, &dir).unwrap();
    t.run(&mut |_| {}).unwrap();
    // blow the weights up: the next loss is not finite
    t.cfg.epochs = 3;
    t.opt.cfg.lr = 1e38;
    t.opt.cfg.rms_init = 1e-30;
    let err = t.run(&mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("non-finite"), "{err}");
    let ck = find_checkpoint(&dir).unwrap();
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["epoch"], 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// One loss part (`part` picks it) of every step of a run of `cfg` in a fresh folder `name`.
fn step_values(
    cfg: TrainConfig,
    name: &str,
    part: fn(&gousm_train::loss::LossParts) -> f32,
) -> Vec<f32> {
    let dir = tmp(name);
    let mut t = Trainer::new(cfg, &dir).unwrap();
    let mut values = Vec::new();
    t.run(&mut |e| {
        if let Event::Step { parts: p, .. } = e {
            values.push(part(p))
        }
    })
    .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    values
}

/// The sum of the last three values is below the sum of the first three.
fn assert_falls(values: &[f32], what: &str) {
    let first = values[..3].iter().sum::<f32>();
    let last = values[values.len() - 3..].iter().sum::<f32>();
    assert!(last < first, "{what} did not decrease: {values:?}");
}

/// 12 RMSProp steps on one whole scene, no augmentation, no masks, no validation.
fn fixed_scene_cfg() -> TrainConfig {
    let mut c = one_epoch_cfg();
    c.steps_per_epoch = 12;
    c.data.synth_train = 1;
    c.data.val = String::new();
    c.augment.flip = 0.0;
    c.augment.photometric = false;
    c.crop = [0, 0];
    c.mask_mode = MaskMode::None;
    c.optim.lr = 3e-3;
    c
}

#[test]
fn loss_decreases_on_a_fixed_pair() {
    // 12 RMSProp steps on one scene (no augmentation): the unsupervised loss must go down.
    let losses = step_values(fixed_scene_cfg(), "fit", |p| p.total);
    assert_falls(&losses, "unsupervised loss");
}

#[test]
fn combined_mode_adds_the_supervised_term_and_fits_the_ground_truth() {
    // Sec 5.5: with `supervised` on and a source that has GT, every step carries the L1 term,
    // and on one fixed scene that term (the mean |d - gt| of the stages) goes down. Without it,
    // the term is 0 on the same data.
    let run = |supervised: bool| {
        let mut c = fixed_scene_cfg();
        c.supervised = supervised;
        let name = if supervised { "combined" } else { "goat-only" };
        step_values(c, name, |p| p.supervised)
    };
    let sup = run(true);
    assert!(sup.iter().all(|s| s.is_finite() && *s > 0.0), "{sup:?}");
    assert_falls(&sup, "supervised L1");
    assert!(run(false).iter().all(|s| *s == 0.0));
}

#[test]
fn supervised_pretraining_then_goat_schedule() {
    // Two pretraining epochs (supervised term only, no photometric term, no masks), then one GOAT
    // epoch whose masks come from the pretrained model (Alg 1 line 4 at the first GOAT epoch).
    let dir = tmp("pretrain");
    let mut c = pretraining_cfg(3, 2);
    c.loss.supervised_kind = gousm_train::loss::SupervisedKind::SmoothL1;
    let mut t = Trainer::new(c, &dir).unwrap();
    let mut epoch = 0;
    let mut steps: Vec<(usize, f32, f32)> = Vec::new();
    let mut mask_epochs = Vec::new();
    t.run(&mut |e| match e {
        Event::EpochStart { epoch: e, .. } => epoch = e,
        Event::Step { parts, .. } => steps.push((epoch, parts.reconstruction, parts.supervised)),
        Event::MasksUpdated { epoch, samples, .. } => mask_epochs.push((epoch, samples)),
        _ => {}
    })
    .unwrap();
    assert_eq!(steps.len(), 9);
    for &(e, rec, sup) in &steps {
        if e <= 2 {
            assert_eq!(
                rec, 0.0,
                "photometric term computed in pretraining epoch {e}"
            );
            assert!(sup > 0.0 && sup.is_finite(), "epoch {e}: {sup}");
        } else {
            assert!(rec > 0.0, "no photometric term in GOAT epoch {e}");
        }
    }
    // masks only before epoch 3, for the samples that epoch trains on (3 steps, both flips)
    assert_eq!(mask_epochs.len(), 1);
    assert_eq!(mask_epochs[0].0, 3);
    assert!(
        mask_epochs[0].1 >= 2 && mask_epochs[0].1 <= 6,
        "{mask_epochs:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn supervised_pretraining_fits_the_ground_truth() {
    let mut c = fixed_scene_cfg();
    c.supervised_epochs = 1;
    let sup = step_values(c, "pretrain-fit", |p| p.supervised);
    assert_falls(&sup, "supervised term");
}

#[test]
fn init_starts_from_the_given_weights_and_refuses_another_network() {
    let dir = tmp("init");
    let c = one_epoch_cfg();
    let a = Trainer::new(c.clone(), &dir).unwrap();
    let w = dir.join("w.safetensors");
    gousm_model::net::save(&w, &a.varmap, &a.net_cfg).unwrap();
    let mut c2 = c.clone();
    c2.seed = 99; // another random init, replaced by the file
    c2.init = Some(w.display().to_string());
    let b = Trainer::new(c2, &dir).unwrap();
    assert_eq!(weights(&a), weights(&b));
    let mut c3 = c;
    c3.preset = "edge".into();
    c3.init = Some(w.display().to_string());
    let e = Trainer::new(c3, &dir).err().unwrap().to_string();
    assert!(e.contains("tiny") && e.contains("edge"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn frozen_parts_keep_their_weights_while_the_rest_trains() {
    let dir = tmp("freeze");
    let mut c = one_epoch_cfg();
    c.optim.freeze = vec!["feature.".into(), "aggregation.".into()];
    let mut t = Trainer::new(c, &dir).unwrap();
    let before = weights(&t);
    t.run(&mut |_| {}).unwrap();
    let after = weights(&t);
    let trained = |n: &str| !n.ends_with("running_mean") && !n.ends_with("running_var");
    let mut moved = 0;
    for ((n, a), (_, b)) in before.iter().zip(&after) {
        if n.starts_with("feature.") || n.starts_with("aggregation.") {
            if trained(n) {
                assert_eq!(a, b, "{n} is frozen but changed");
            }
        } else if a != b {
            moved += 1;
        }
    }
    assert!(moved > 0, "no refinement weight was trained");
    // A prefix that names nothing is refused.
    let mut c = tiny_cfg();
    c.optim.freeze = vec!["features.".into()];
    let e = Trainer::new(c, &dir).err().unwrap().to_string();
    assert!(e.contains("\"features.\""), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_resumed_run_can_change_its_schedule_but_not_its_data() {
    // one pretraining epoch, then resumed to 3 epochs with pretraining lengthened to 2: epoch 2
    // is supervised only, epoch 3 a GOAT epoch, and the new schedule is what the next checkpoint
    // records.
    let dir = tmp("reconfigure");
    let c = pretraining_cfg(1, 1);
    let mut a = Trainer::new(c, &dir).unwrap();
    a.run(&mut |_| {}).unwrap();
    let mut b = Trainer::resume(&dir, None, Some(3)).unwrap();
    let mut longer = b.cfg.clone();
    longer.supervised_epochs = 2;
    b.reconfigure(longer).unwrap();
    let mut epoch = 0;
    let mut rec = Vec::new();
    b.run(&mut |e| match e {
        Event::EpochStart { epoch: e, .. } => epoch = e,
        Event::Step { parts, .. } => rec.push((epoch, parts.reconstruction)),
        _ => {}
    })
    .unwrap();
    assert_eq!(rec.len(), 6);
    for (e, r) in &rec {
        assert_eq!(*r == 0.0, *e == 2, "epoch {e}: reconstruction {r}");
    }
    let mut again = Trainer::resume(&dir, None, None).unwrap();
    assert_eq!(again.cfg.supervised_epochs, 2);
    let mut other_data = again.cfg.clone();
    other_data.data.synth_train = 5;
    let e = again.reconfigure(other_data).err().unwrap().to_string();
    assert!(e.contains("data"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
