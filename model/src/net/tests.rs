use super::*;
use crate::ops::testutil::rand_tensor;
use candle_core::{DType, Device, Tensor};

fn pair(h: usize, w: usize, seed: u64) -> (Tensor, Tensor) {
    let l = ((rand_tensor(&[1, 3, h, w], seed, DType::F32) + 1.0).unwrap() * 0.5).unwrap();
    let r = ((rand_tensor(&[1, 3, h, w], seed + 1, DType::F32) + 1.0).unwrap() * 0.5).unwrap();
    (l, r)
}

/// `tiny` whose refinement stages read a local correlation (radius 1).
fn tiny_corr() -> GousmConfig {
    let mut c = GousmConfig::tiny();
    c.name = "tiny-corr".into();
    for r in &mut c.refine {
        r.corr_radius = 1;
    }
    c
}

/// `tiny` whose refinement stages carry conv biases, no batch norms.
pub(crate) fn tiny_plain() -> GousmConfig {
    let mut c = GousmConfig::tiny();
    c.name = "tiny-plain".into();
    c.refine = c.refine.map(RefineCfg::without_batch_norm);
    c
}

/// `tiny` with the semi-global aggregation.
fn tiny_sgm() -> GousmConfig {
    let mut c = GousmConfig::tiny();
    c.name = "tiny-sgm".into();
    c.semi_global = true;
    c
}

/// A temporary folder named after `test` and this process, and the weight file to save in it.
fn weights_in_temp_dir(test: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("{test}-{}", std::process::id()));
    let path = dir.join("w.safetensors");
    (dir, path)
}

/// A network of `cfg` built with `seed`, its weights saved at `path`.
fn built_and_saved(cfg: &GousmConfig, seed: u64, path: &std::path::Path) -> Gousm {
    let (net, vm) = build(cfg, seed, &Device::Cpu).unwrap();
    save(path, &vm, cfg).unwrap();
    net
}

/// The message of the error of loading the weights at `path` exactly into `cfg`.
fn load_error(path: &std::path::Path, cfg: &GousmConfig) -> String {
    load_weights(path, cfg, &Device::Cpu)
        .err()
        .unwrap()
        .to_string()
}

/// Sets the semi-global aggregation's gain (the value used) of a built network.
pub(crate) fn set_semi_global_gain(vm: &candle_nn::VarMap, gain: f32) {
    set_semi_global_scalar(vm, spec::SemiGlobalParams::GAIN, &[gain]);
}

/// Sets tensor `name` of a built network to the stored form of the values used, `v`.
pub(crate) fn set_semi_global_scalar(vm: &candle_nn::VarMap, name: &str, v: &[f32]) {
    let data = vm.data().lock().unwrap();
    let stored: Vec<f32> = v
        .iter()
        .map(|x| x / spec::SemiGlobalParams::SCALE as f32)
        .collect();
    data[name]
        .set(&Tensor::new(stored.as_slice(), &Device::Cpu).unwrap())
        .unwrap();
}

/// Asserts that `a` and `b` give every stage of an inference pass bit for bit; `a`'s stages.
fn assert_same_stages(a: &Gousm, b: &Gousm, l: &Tensor, r: &Tensor) -> Vec<Tensor> {
    let want = a.forward(l, r, 3, false).unwrap();
    let got = b.forward(l, r, 3, false).unwrap();
    for (s, (x, y)) in want.iter().zip(&got).enumerate() {
        let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(x, y, "stage {s}");
    }
    want
}

/// The values of stage `stage`, the last one run, of an inference pass.
fn last_stage_values(net: &Gousm, l: &Tensor, r: &Tensor, stage: usize) -> Vec<f32> {
    let v = || {
        net.forward(l, r, stage, false)?[stage]
            .flatten_all()?
            .to_vec1()
    };
    v().unwrap()
}

#[test]
fn stages_have_the_contract_shapes_for_odd_sizes() {
    for cfg in [GousmConfig::tiny(), tiny_corr(), tiny_sgm()] {
        stages_have_the_contract_shapes(&cfg);
    }
}

fn stages_have_the_contract_shapes(cfg: &GousmConfig) {
    let (net, _vm) = build(cfg, 1, &Device::Cpu).unwrap();
    for (h, w) in [(13, 21), (8, 16), (17, 9)] {
        let (l, r) = pair(h, w, 3);
        let out = net.forward(&l, &r, 3, false).unwrap();
        assert_eq!(out.len(), 4);
        for (s, d) in out.iter().enumerate() {
            let f = stage_factor(s);
            assert_eq!(
                d.dims(),
                &[1, 1, h.div_ceil(f), w.div_ceil(f)],
                "stage {s} at {h}x{w}"
            );
            let min: f32 = d
                .flatten_all()
                .unwrap()
                .min(0)
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(min >= 0.0, "negative disparity at stage {s}");
        }
        // Stopping early returns the same prefix.
        for last in 0..3 {
            let part = net.forward(&l, &r, last, false).unwrap();
            assert_eq!(part.len(), last + 1);
            let a: Vec<f32> = part[last].flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = out[last].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(a, b);
        }
    }
    assert!(
        net.forward(&pair(8, 8, 1).0, &pair(8, 8, 1).1, 4, false)
            .is_err()
    );
    assert!(
        net.forward(&pair(8, 8, 1).0, &pair(8, 16, 1).1, 0, false)
            .is_err()
    );
}

#[test]
fn stage0_is_within_the_disparity_range() {
    let cfg = GousmConfig::tiny();
    let (net, _vm) = build(&cfg, 2, &Device::Cpu).unwrap();
    let (l, r) = pair(16, 24, 5);
    let d0 = last_stage_values(&net, &l, &r, 0);
    let top = (8 * (cfg.levels() - 1)) as f32;
    assert!(d0.iter().all(|v| *v >= 0.0 && *v <= top + 1e-3));
}

#[test]
fn gradients_reach_every_trainable_parameter() {
    let running = GousmConfig {
        norm_stats: NormStats::Running,
        ..GousmConfig::tiny()
    };
    for cfg in [
        GousmConfig::tiny(),
        running,
        tiny_corr(),
        tiny_sgm(),
        tiny_plain(),
    ] {
        gradients_reach_every_parameter_of(&cfg);
    }
}

fn gradients_reach_every_parameter_of(cfg: &GousmConfig) {
    let (net, vm) = build(cfg, 3, &Device::Cpu).unwrap();
    if cfg.semi_global {
        // The random network's scores differ by less than the initial penalties between
        // levels, so that no path would take a penalised branch (and the penalties would get
        // no gradient).
        set_semi_global_gain(&vm, 0.5);
        set_semi_global_scalar(&vm, spec::SemiGlobalParams::PENALTIES, &[1e-4, 3e-4]);
    }
    let (l, r) = pair(16, 24, 7);
    // Evaluation is differentiable with the running statistics only (the batch's statistics
    // at inference have no backward: training runs candle's batch norm).
    let evals = [false]
        .into_iter()
        .filter(|_| cfg.norm_stats == NormStats::Running);
    for train in [true].into_iter().chain(evals) {
        let out = net.forward(&l, &r, 3, train).unwrap();
        let mut loss = out[0].mean_all().unwrap();
        for o in &out[1..] {
            loss = (loss + o.mean_all().unwrap()).unwrap();
        }
        let grads = loss.backward().unwrap();
        let vars = trainable_vars(&vm);
        assert!(!vars.is_empty());
        let names = tensor_names(cfg).unwrap();
        let trainable: Vec<&String> = names
            .iter()
            .map(|(n, _)| n)
            .filter(|n| !n.ends_with("running_mean") && !n.ends_with("running_var"))
            .collect();
        assert_eq!(trainable.len(), vars.len());
        for (v, name) in vars.iter().zip(trainable) {
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name} (train {train})"));
            let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n.is_finite(), "{name}: non-finite gradient");
            if name == "aggregation.out.bias" {
                // The soft-argmax is invariant to a constant added to every score: this bias
                // has no effect on any output, its exact gradient is 0 (rounding aside).
                assert!(n < 1e-10, "{name}: gradient {n}, expected 0");
                continue;
            }
            assert!(n > 0.0, "{name}: zero gradient (train {train})");
        }
    }
}

#[test]
fn save_load_round_trip_and_wrong_preset_is_refused() {
    let (dir, path) = weights_in_temp_dir("gousm-net-test");
    let cfg = GousmConfig::tiny();
    let net = built_and_saved(&cfg, 4, &path);
    assert_eq!(load_config(&config_path(&path)).unwrap(), cfg);
    let (net2, _) = load_weights(&path, &cfg, &Device::Cpu).unwrap();
    let (l, r) = pair(9, 17, 9);
    let a = last_stage_values(&net, &l, &r, 3);
    let b = last_stage_values(&net2, &l, &r, 3);
    assert_eq!(a, b);
    let err = load_error(&path, &GousmConfig::edge());
    assert!(err.contains("do not fit the 'edge'"), "{err}");
    assert!(load_weights(&dir.join("none.safetensors"), &cfg, &Device::Cpu).is_err());
    std::fs::write(dir.join("junk.safetensors"), b"not a file").unwrap();
    let err = load_error(&dir.join("junk.safetensors"), &cfg);
    assert!(err.contains("junk.safetensors"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn grown_network_computes_what_its_source_did_and_learns_its_new_inputs() {
    let (dir, path) = weights_in_temp_dir("gousm-grow-test");
    let (small, big) = (GousmConfig::tiny(), tiny_corr());
    assert!(small.grows_into(&big));
    assert!(!big.grows_into(&small));
    assert!(!GousmConfig::edge().grows_into(&big));
    assert!(GousmConfig::wide().grows_into(&GousmConfig::wide_corr()));
    let net = built_and_saved(&small, 6, &path);
    // Exact loading refuses the wider conv_in; growing accepts it.
    let err = load_error(&path, &big);
    assert!(err.contains("conv_in.weight has shape"), "{err}");
    let (grown, gvm) = load_weights_grown(&path, None, &big, &Device::Cpu).unwrap();
    let (l, r) = pair(13, 27, 21);
    assert_same_stages(&net, &grown, &l, &r);
    // The appended (correlation) input channels start at zero and get a gradient.
    let out = grown.forward(&l, &r, 3, true).unwrap();
    let loss = out[3].mean_all().unwrap();
    let grads = loss.backward().unwrap();
    let data = gvm.data().lock().unwrap();
    for (s, rc) in big.refine.iter().enumerate() {
        let w = &data[&format!("refine{}.conv_in.weight", s + 1)];
        let cin = w.dims()[1];
        let new = w
            .narrow(1, cin - rc.corr_channels(), rc.corr_channels())
            .unwrap();
        let abs: f32 = new.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert_eq!(abs, 0.0, "stage {}", s + 1);
        let g = grads.get(w.as_tensor()).unwrap();
        let g = g
            .narrow(1, cin - rc.corr_channels(), rc.corr_channels())
            .unwrap();
        let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(
            n > 0.0,
            "no gradient into stage {}'s correlation inputs",
            s + 1
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn convex_stages_grow_from_bilinear_ones_computing_the_same_and_their_gates_learn() {
    let (dir, path) = weights_in_temp_dir("gousm-convex-test");
    let small = GousmConfig::tiny();
    let mut big = small.clone();
    for r in &mut big.refine {
        r.convex_upsample = true;
    }
    assert!(small.grows_into(&big) && !big.grows_into(&small));
    let net = built_and_saved(&small, 9, &path);
    let err = load_error(&path, &big);
    assert!(err.contains("conv_out.weight has shape"), "{err}");
    let (grown, gvm) = load_weights_grown(&path, None, &big, &Device::Cpu).unwrap();
    let (l, r) = pair(19, 34, 4);
    assert_same_stages(&net, &grown, &l, &r);
    // The gate and logits start at zero; the gate gets a gradient at every stage.
    let out = grown.forward(&l, &r, 3, true).unwrap();
    let loss = out[1..]
        .iter()
        .map(|o| o.mean_all().unwrap())
        .reduce(|a, b| (a + b).unwrap())
        .unwrap();
    let grads = loss.backward().unwrap();
    let data = gvm.data().lock().unwrap();
    for s in 1..=3 {
        let w = &data[&format!("refine{s}.conv_out.weight")];
        assert_eq!(w.dims()[0], crate::ops::CONVEX_CHANNELS);
        let new = w.narrow(0, 1, crate::ops::CONVEX_CHANNELS - 1).unwrap();
        let abs: f32 = new.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert_eq!(abs, 0.0, "stage {s}");
        let g = grads.get(w.as_tensor()).unwrap().narrow(0, 1, 1).unwrap();
        let n: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(n > 0.0, "no gradient into stage {s}'s gate");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn refinement_without_batch_norm_loads_batch_norm_weights_folded_by_their_running_statistics() {
    let (dir, path) = weights_in_temp_dir("gousm-fold-test");
    // The source evaluates its batch norms by the running statistics: what the folded convs
    // compute. Its running statistics are made unlike the initial (0, 1), so that a fold that
    // dropped them would fail.
    let src = GousmConfig {
        norm_stats: NormStats::Running,
        ..GousmConfig::tiny()
    };
    let (net, vm) = build(&src, 8, &Device::Cpu).unwrap();
    {
        let data = vm.data().lock().unwrap();
        let mut vars: Vec<_> = data.iter().collect();
        vars.sort_by(|a, b| a.0.cmp(b.0));
        for (i, (name, var)) in vars.into_iter().enumerate() {
            let k = i as f32;
            let v = if name.ends_with("running_mean") {
                0.1 * (k % 5.0) - 0.2
            } else if name.ends_with("running_var") {
                0.5 + 0.3 * (k % 4.0)
            } else {
                continue;
            };
            var.set(&(var.ones_like().unwrap() * v as f64).unwrap())
                .unwrap();
        }
    }
    save(&path, &vm, &src).unwrap();
    let plain = GousmConfig {
        norm_stats: NormStats::Running,
        ..tiny_plain()
    };
    assert!(src.grows_into(&plain));
    let names = tensor_names(&plain).unwrap();
    assert!(names.iter().any(|(n, _)| n == "refine1.conv_in.bias"));
    assert!(
        !names
            .iter()
            .any(|(n, _)| n.starts_with("refine1.conv_in.bn"))
    );
    assert!(
        names
            .iter()
            .any(|(n, _)| n == "feature.conv1.bn.running_var")
    );
    let err = load_error(&path, &plain);
    assert!(err.contains("missing refine"), "{err}");
    let (folded, _) = load_weights_grown(&path, None, &plain, &Device::Cpu).unwrap();
    let (l, r) = pair(13, 27, 22);
    let want = net.forward(&l, &r, 3, false).unwrap();
    let got = folded.forward(&l, &r, 3, false).unwrap();
    for (s, (x, y)) in want.iter().zip(&got).enumerate() {
        let d = crate::ops::testutil::max_abs(&(x - y).unwrap());
        let m = crate::ops::testutil::max_abs(x);
        assert!(
            d <= 1e-4 * m.max(1.0),
            "stage {s}: differs by {d} (values up to {m})"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn network_grown_with_semi_global_aggregation_starts_at_its_initial_values_and_learns() {
    let (dir, path) = weights_in_temp_dir("gousm-grow-sgm");
    let (small, big) = (GousmConfig::tiny(), tiny_sgm());
    assert!(small.grows_into(&big) && !big.grows_into(&small));
    assert!(GousmConfig::wide().grows_into(&GousmConfig::wide_sgm()));
    let net = built_and_saved(&small, 8, &path);
    let err = load_error(&path, &big);
    assert!(err.contains("missing aggregation.semi_global"), "{err}");
    let (grown, gvm) = load_weights_grown(&path, None, &big, &Device::Cpu).unwrap();
    {
        let data = gvm.data().lock().unwrap();
        let stored = |n: &str| data[n].as_tensor().to_vec1::<f32>().unwrap();
        let i = spec::SemiGlobalParams::INITIAL;
        let k = spec::SemiGlobalParams::SCALE as f32;
        assert_eq!(stored(spec::SemiGlobalParams::GAIN), [i.gain / k]);
        assert_eq!(
            stored(spec::SemiGlobalParams::PENALTIES),
            i.penalties.map(|p| p / k)
        );
    }
    // At gain 0 it computes what the saved network did, bit for bit.
    set_semi_global_gain(&gvm, 0.0);
    let (l, r) = pair(21, 35, 4);
    let want = assert_same_stages(&net, &grown, &l, &r);
    let gain = gvm.data().lock().unwrap()[spec::SemiGlobalParams::GAIN].clone();
    let loss = grown.forward(&l, &r, 0, true).unwrap()[0]
        .mean_all()
        .unwrap();
    let g = loss.backward().unwrap();
    let g: Vec<f32> = g.get(gain.as_tensor()).unwrap().to_vec1().unwrap();
    assert!(g[0] != 0.0, "no gradient into the gain");
    // With a gain the aggregation changes the answer.
    set_semi_global_gain(&gvm, 2.0);
    let changed = grown.forward(&l, &r, 0, false).unwrap();
    assert!(
        crate::ops::testutil::max_abs(&(&changed[0] - &want[0]).unwrap()) > 1e-3,
        "a gain of 2 left stage 0 unchanged"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn batch_norm_train_uses_batch_stats_and_eval_uses_running_stats() {
    let cfg = GousmConfig {
        norm_stats: NormStats::Running,
        ..GousmConfig::tiny()
    };
    let (net, vm) = build(&cfg, 5, &Device::Cpu).unwrap();
    let (l, r) = pair(16, 16, 11);
    let key = "feature.conv1.bn.running_mean";
    let get = |vm: &candle_nn::VarMap| -> Vec<f32> {
        vm.data().lock().unwrap()[key]
            .as_tensor()
            .to_vec1()
            .unwrap()
    };
    let before = get(&vm);
    let e1 = last_stage_values(&net, &l, &r, 1);
    assert_eq!(get(&vm), before, "eval must not touch running statistics");
    let t: Vec<f32> = net.forward(&l, &r, 1, true).unwrap()[1]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_ne!(get(&vm), before, "train must update running statistics");
    assert_ne!(
        t, e1,
        "train (batch statistics) and eval (running statistics) should differ"
    );
    let e2 = last_stage_values(&net, &l, &r, 1);
    let e3 = last_stage_values(&net, &l, &r, 1);
    assert_eq!(e2, e3, "eval is deterministic");
}

#[test]
fn eval_with_batch_statistics_is_the_training_forward_without_its_side_effect() {
    let cfg = GousmConfig::tiny();
    assert_eq!(cfg.norm_stats, NormStats::Batch, "the presets' choice");
    let (net, vm) = build(&cfg, 5, &Device::Cpu).unwrap();
    let (l, r) = pair(24, 32, 12);
    let means = |vm: &candle_nn::VarMap| -> Vec<Vec<f32>> {
        let data = vm.data().lock().unwrap();
        let mut keys: Vec<&String> = data
            .keys()
            .filter(|k| k.ends_with("running_mean"))
            .collect();
        keys.sort();
        keys.iter()
            .map(|k| data[*k].as_tensor().to_vec1().unwrap())
            .collect()
    };
    let before = means(&vm);
    let eval = net.forward(&l, &r, 3, false).unwrap();
    assert_eq!(means(&vm), before, "eval must not touch running statistics");
    let train = net.forward(&l, &r, 3, true).unwrap();
    assert_ne!(means(&vm), before, "train updates them");
    for (s, (e, t)) in eval.iter().zip(&train).enumerate() {
        let (e, t): (Vec<f32>, Vec<f32>) = (
            e.flatten_all().unwrap().to_vec1().unwrap(),
            t.flatten_all().unwrap().to_vec1().unwrap(),
        );
        let worst = e
            .iter()
            .zip(&t)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-3, "stage {s}: eval and train differ by {worst}");
    }
    // The running statistics are not read: changing them changes nothing.
    let after = net.forward(&l, &r, 3, false).unwrap();
    let (a, e): (Vec<f32>, Vec<f32>) = (
        after[3].flatten_all().unwrap().to_vec1().unwrap(),
        eval[3].flatten_all().unwrap().to_vec1().unwrap(),
    );
    assert_eq!(a, e);
    // And the running ones give another answer (the test has teeth).
    let running = GousmConfig {
        norm_stats: NormStats::Running,
        ..cfg
    };
    let (net_r, _) = build(&running, 5, &Device::Cpu).unwrap();
    let r3: Vec<f32> = net_r.forward(&l, &r, 3, false).unwrap()[3]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_ne!(r3, e);
}

#[test]
fn eval_fold_matches_unfolded_batch_norm() {
    // Folding BN into the convolution must equal conv -> BN(eval) -> activation.
    use crate::ops::{Act, Conv2dCfg, conv2d, conv2d_act};
    use candle_nn::{ModuleT, VarBuilder, VarMap};
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let bn = candle_nn::batch_norm(3, 1e-5, vb.pp("bn")).unwrap();
    let w = rand_tensor(&[3, 2, 3, 3], 1, DType::F32);
    let x = rand_tensor(&[1, 2, 5, 6], 2, DType::F32);
    // Move the running statistics away from (0, 1).
    for _ in 0..3 {
        bn.forward_t(
            &conv2d(&x, &w, None, Conv2dCfg::same(3, 1, 1)).unwrap(),
            true,
        )
        .unwrap();
    }
    let cfg = Conv2dCfg::same(3, 1, 1);
    let want = candle_nn::ops::leaky_relu(
        &bn.forward_t(&conv2d(&x, &w, None, cfg).unwrap(), false)
            .unwrap(),
        0.2,
    )
    .unwrap();
    let s = (bn.running_var() + 1e-5)
        .unwrap()
        .sqrt()
        .unwrap()
        .recip()
        .unwrap();
    let wf = w.broadcast_mul(&s.reshape((3, 1, 1, 1)).unwrap()).unwrap();
    let bf = bn.running_mean().mul(&s).unwrap().neg().unwrap();
    let got = conv2d_act(&x, &wf, Some(&bf), cfg, Act::Leaky(0.2)).unwrap();
    let d: f32 = (got - want)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(d < 1e-5, "{d}");
}

#[test]
fn mac_counts_are_consistent() {
    let p = macs(&GousmConfig::paper(), 384, 1248);
    let e = macs(&GousmConfig::edge(), 384, 1248);
    assert!(e.total() < p.total() / 10);
    // Hand value: paper correlation = 48*156 pixels * 24 levels * 32 channels.
    assert_eq!(p.cost_volume, 48 * 156 * 24 * 32);
    // Paper aggregation: 4 layers 32->32 and one 32->1, 27 taps.
    assert_eq!(p.aggregation, 48 * 156 * 24 * 27 * (4 * 32 * 32 + 32));
    assert_eq!(e.through_stage(3), e.total());
    // The local correlation: 5 offsets x (16 channels at 1/4, 8 at 1/2, 3 images at full
    // resolution) per pixel, plus conv_in's 5 more input channels at each stage.
    let (w, wc) = (
        macs(&GousmConfig::wide(), 384, 1248),
        macs(&GousmConfig::wide_corr(), 384, 1248),
    );
    let px = |f: usize| ((384 / f) * (1248 / f)) as u64;
    let conv_in = |f: usize, cout: u64| px(f) * 9 * 5 * cout;
    assert_eq!(wc.refine[0] - w.refine[0], px(4) * 5 * 16 + conv_in(4, 16));
    assert_eq!(wc.refine[1] - w.refine[1], px(2) * 5 * 8 + conv_in(2, 8));
    assert_eq!(wc.refine[2] - w.refine[2], px(1) * 5 * 3 + conv_in(1, 4));
    assert_eq!(wc.through_stage(0), w.through_stage(0));
    // Padding: 375x1242 costs the same as 376x1248.
    assert_eq!(
        macs(&GousmConfig::edge(), 375, 1242),
        macs(&GousmConfig::edge(), 376, 1248)
    );
}

#[test]
fn presets_are_valid_and_serialise() {
    for name in GousmConfig::PRESETS {
        let c = GousmConfig::preset(name).unwrap();
        assert_eq!(c.name, name);
        c.validate().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        let back: GousmConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
    }
    // The default weights' network: wide-sgm's tensors but conv biases in its refinement, and
    // 10 more outputs of the last 3x3 conv of the two convex stages (16 and 8 channels in, at
    // 1/4 and 1/2 of 1248x384).
    let (plain, sgm) = (GousmConfig::wide_plain(), GousmConfig::wide_sgm());
    assert!(plain.refine.iter().all(|r| r.no_batch_norm));
    let convex: u64 = 10 * 9 * (16 * 96 * 312 + 8 * 192 * 624);
    assert_eq!(
        macs(&plain, 384, 1248).total(),
        macs(&sgm, 384, 1248).total() + convex
    );
    assert!(sgm.grows_into(&plain));
    assert!(GousmConfig::preset("nope").is_none());
}

#[test]
fn spec_names_and_shapes_are_the_built_network_s_variables() {
    for cfg in [
        GousmConfig::tiny(),
        GousmConfig::edge(),
        GousmConfig::wide(),
        GousmConfig::wide_corr(),
        GousmConfig::wide_sgm(),
        GousmConfig::paper(),
        tiny_corr(),
        tiny_sgm(),
    ] {
        let (_, vm) = build(&cfg, 0, &Device::Cpu).unwrap();
        let data = vm.data().lock().unwrap();
        let mut built: Vec<(String, Vec<usize>)> = data
            .iter()
            .map(|(n, v)| (n.clone(), v.dims().to_vec()))
            .collect();
        built.sort();
        assert_eq!(tensor_names(&cfg).unwrap(), built, "{}", cfg.name);
    }
}

#[test]
fn mac_counts_per_part_are_pinned() {
    // Values of the per-part formula the count had before it was derived from NetSpec
    // (features both views, correlation, aggregation, refinement 1/4, 1/2, full) at 1248x384.
    let want = [
        (
            "edge",
            603832320,
            2875392,
            194088960,
            [114296832, 250159104, 155271168],
        ),
        (
            "wide",
            1493286912,
            5750784,
            698720256,
            [366612480, 250159104, 155271168],
        ),
        (
            "paper",
            4286251008,
            5750784,
            20029980672,
            [1975394304, 7901577216, 27189706752],
        ),
    ];
    for (name, features, cost_volume, aggregation, refine) in want {
        let m = macs(&GousmConfig::preset(name).unwrap(), 384, 1248);
        let pinned = MacCount {
            features,
            cost_volume,
            aggregation,
            refine,
        };
        assert_eq!(m, pinned, "{name}");
    }
}
