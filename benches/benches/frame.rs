//! The per-frame work around the forward pass, at 1248x384 on one thread: the received rows
//! into the network input (interleaved RGB8 to planar f32, the receive stage's work) and the post stage's own work after
//! occlusion and GOAPP, the published forms (f16 disparity and depth; the confidence lowered on
//! masked pixels and turned into 8 bits). Thread CPU time, median of 200 (`cargo bench -p
//! gousm-benches --bench frame`). The occlusion mask and GOAPP are timed by the geometry bench.

use gousm_benches::{cpu_median_ms, where_run};
use gousm_model::rng::Rng;
use gousm_runtime::frame::{FrameFormat, FrameSlot, RowPixels};

fn slot(w: usize, h: usize) -> FrameSlot {
    let mut s = FrameSlot::new(FrameFormat {
        width: w,
        height: h,
    });
    let mut rng = Rng::new(4);
    for (i, d) in s.disparity.data.iter_mut().enumerate() {
        // a ground-like ramp with some holes and non-values
        let y = i / w;
        *d = match rng.below(50) {
            0 => 0.0,
            1 => f32::NAN,
            _ => 1.0 + 90.0 * (y as f32 / h as f32).powi(2) + rng.range(-0.5, 0.5),
        };
    }
    for c in &mut s.confidence {
        *c = rng.f32();
    }
    for m in &mut s.mask.data {
        *m = u8::from(rng.bool(0.15));
    }
    s.meta.focal_px = 721.0;
    s.meta.baseline_m = 0.54;
    s
}

fn main() {
    println!("{}", where_run());
    let (w, h) = (1248, 384);
    let mut s = slot(w, h);
    let conf = s.confidence.clone();
    println!("\n| {w}x{h}, thread CPU time, median of 200 | ms |\n|---|---|");
    let mut rng = Rng::new(5);
    let rgb: Vec<u8> = (0..6 * w * h).map(|_| rng.below(256) as u8).collect();
    let (left, right) = rgb.split_at(3 * w * h);
    let row = 3 * w;
    let rows = cpu_median_ms(200, || {
        for y in 0..h {
            let span = row * y..row * (y + 1);
            s.write_row(y, &left[span.clone()], &right[span], RowPixels::Rgb8);
        }
    });
    println!(
        "| received RGB8 rows into the network input, both views (`FrameSlot::write_row`) | {rows:.3} |"
    );
    let mut f16_out = vec![0u16; w * h];
    let outputs = cpu_median_ms(200, || s.disparity_f16_into(&mut f16_out));
    println!("| f16 disparity (`disparity_f16_into`) | {outputs:.3} |");
    let scalar = cpu_median_ms(200, || s.disparity_f16_into_scalar(&mut f16_out));
    println!("| the same, scalar reference | {scalar:.3} |");
    let mut u8_out = vec![0u8; w * h];
    let confidence = cpu_median_ms(200, || {
        s.confidence.copy_from_slice(&conf);
        s.finish_confidence(0.5).expect("sizes");
        s.confidence_u8_into(&mut u8_out).expect("sizes")
    });
    let copy = cpu_median_ms(200, || s.confidence.copy_from_slice(&conf));
    println!(
        "| confidence lowered on the mask + 8 bits (`finish_confidence`, `confidence_u8_into`, copy subtracted) | {:.3} |",
        confidence - copy
    );
    let mut depth_out = vec![0f32; w * h];
    let depth = cpu_median_ms(200, || s.depth_into(&mut depth_out));
    println!("| depth (`depth_into`) | {depth:.3} |");
    let mut mask_out = vec![0u8; w * h];
    let mask = cpu_median_ms(200, || mask_out.copy_from_slice(&s.mask.data));
    println!("| mask copy | {mask:.3} |");
}
