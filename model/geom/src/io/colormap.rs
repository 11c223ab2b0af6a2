//! Readable disparity pictures: the magma colour map over a fixed, stated range, a legend bar with
//! tick labels, and an occlusion overlay on the left image.
//!
//! - **Map**: magma (van der Walt and Smith, the matplotlib perceptual maps). Its published
//!   256-entry table is sampled here at every 8th entry (33 knots, rounded to 8-bit sRGB) and
//!   interpolated linearly into a 256-level lookup table at compile time; the interpolation differs
//!   from the full table by at most 1.6 levels of 255. The lightness (CIE L*) rises monotonically
//!   from black-violet (0) to pale yellow (1), so a brighter colour always means a larger disparity
//!   (nearer), unlike hue-cycling maps where one colour stands for several disparities.
//! - **Range**: a [`DisparityRange`] `[min, max]` in pixels, fixed by the caller, not fitted to the
//!   frame, so two pictures with the same range compare. Disparities outside it clamp to its ends;
//!   pixels with no value (`d <= 0` or non-finite) are neutral grey [`NO_VALUE`], a colour magma
//!   never takes.
//! - **Legend**: a strip of [`LEGEND_HEIGHT`] rows below the picture (when the picture is at least
//!   [`LEGEND_MIN_WIDTH`] px wide): the colour bar, ticks at round disparities and their labels,
//!   and the unit, drawn with a built-in 5x7 pixel font.
//! - **Overlay**: occluded pixels of the left image blended half-and-half with [`OVERLAY_COLOR`].

use image::RgbImage;

use crate::error::{GeomError, Result};
use crate::plane::{DisparityMap, Mask};

/// Magma's published table at entries 0, 8, 16, ..., 248 and 255, as 8-bit sRGB.
const MAGMA_KNOTS: [[u8; 3]; 33] = [
    [0, 0, 4],
    [3, 3, 18],
    [10, 8, 34],
    [19, 13, 52],
    [29, 17, 71],
    [41, 17, 90],
    [54, 16, 107],
    [68, 15, 118],
    [81, 18, 124],
    [93, 23, 127],
    [106, 28, 129],
    [118, 33, 129],
    [131, 38, 129],
    [144, 42, 129],
    [156, 46, 127],
    [170, 51, 125],
    [183, 55, 121],
    [196, 60, 117],
    [208, 65, 111],
    [220, 72, 105],
    [231, 82, 99],
    [239, 93, 94],
    [245, 107, 92],
    [249, 121, 93],
    [252, 137, 97],
    [253, 152, 105],
    [254, 167, 114],
    [254, 182, 124],
    [254, 196, 136],
    [254, 211, 149],
    [253, 226, 163],
    [252, 240, 178],
    [252, 253, 191],
];

/// Table entry of knot `k` (the last knot is entry 255, not 256).
const fn knot_entry(k: usize) -> usize {
    if k == 32 { 255 } else { k * 8 }
}

const fn build_lut() -> [[u8; 3]; 256] {
    let mut lut = [[0u8; 3]; 256];
    let mut i = 0;
    while i < 256 {
        let mut k = 0;
        while k < 31 && knot_entry(k + 1) < i {
            k += 1;
        }
        let (e0, e1) = (knot_entry(k), knot_entry(k + 1));
        let w = (i - e0) as f32 / (e1 - e0) as f32;
        let mut c = 0;
        while c < 3 {
            let a = MAGMA_KNOTS[k][c] as f32;
            let b = MAGMA_KNOTS[k + 1][c] as f32;
            lut[i][c] = (a + w * (b - a) + 0.5) as u8;
            c += 1;
        }
        i += 1;
    }
    lut
}

/// The map at 256 levels: `MAGMA[0]` is the far end, `MAGMA[255]` the near end.
pub const MAGMA: [[u8; 3]; 256] = build_lut();

/// Colour of pixels with no disparity value.
pub const NO_VALUE: [u8; 3] = [128, 128, 128];

/// Colour blended into occluded pixels by [`occlusion_overlay`].
pub const OVERLAY_COLOR: [u8; 3] = [255, 0, 200];

/// Rows of the legend strip that [`disparity_picture`] adds below the picture.
pub const LEGEND_HEIGHT: usize = 28;

/// Narrowest picture that gets a legend (narrower ones cannot hold the labels).
pub const LEGEND_MIN_WIDTH: usize = 160;

/// Colour of a normalised value `v` (0 = far end, 1 = near end; clamped; NaN is [`NO_VALUE`]).
pub fn magma(v: f32) -> [u8; 3] {
    if v.is_nan() {
        return NO_VALUE;
    }
    MAGMA[(v.clamp(0.0, 1.0) * 255.0 + 0.5) as usize]
}

/// A fixed disparity range in pixels: `min` maps to the far end of the map, `max` to the near end.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DisparityRange {
    pub min: f32,
    pub max: f32,
}

impl DisparityRange {
    /// `0 <= min < max`, both finite.
    pub fn new(min: f32, max: f32) -> Result<Self> {
        if !(min.is_finite() && max.is_finite() && min >= 0.0 && max > min) {
            return Err(GeomError::Invalid(format!(
                "disparity range {min}..{max}: needs finite 0 <= min < max"
            )));
        }
        Ok(Self { min, max })
    }

    /// `0..max`, the usual range: `max` = the network's largest disparity.
    pub fn up_to(max: f32) -> Result<Self> {
        Self::new(0.0, max)
    }

    /// Lookup level 0..=255 of disparity `d`, `None` for no value (`d <= 0` or non-finite).
    pub fn level(&self, d: f32) -> Option<u8> {
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        let v = ((d - self.min) / (self.max - self.min)).clamp(0.0, 1.0);
        Some((v * 255.0 + 0.5) as u8)
    }

    /// Colour of disparity `d`.
    pub fn color(&self, d: f32) -> [u8; 3] {
        self.level(d).map_or(NO_VALUE, |l| MAGMA[l as usize])
    }
}

/// The disparity map in colour, same size as the map (no legend).
pub fn colorize(disp: &DisparityMap, range: &DisparityRange) -> RgbImage {
    let mut img = RgbImage::new(disp.width as u32, disp.height as u32);
    for (px, &d) in img.pixels_mut().zip(&disp.data) {
        px.0 = range.color(d);
    }
    img
}

/// The colour picture with its legend strip below it when `legend` is set and the map is at least
/// [`LEGEND_MIN_WIDTH`] wide (then `LEGEND_HEIGHT` rows taller than the map); otherwise
/// [`colorize`]'s picture.
pub fn disparity_picture(disp: &DisparityMap, range: &DisparityRange, legend: bool) -> RgbImage {
    let body = colorize(disp, range);
    if !legend || disp.width < LEGEND_MIN_WIDTH {
        return body;
    }
    let strip = legend_strip(disp.width, range);
    let mut img = RgbImage::new(disp.width as u32, (disp.height + LEGEND_HEIGHT) as u32);
    let split = disp.width * disp.height * 3;
    let raw: &mut [u8] = &mut img;
    raw[..split].copy_from_slice(&body);
    raw[split..].copy_from_slice(&strip);
    img
}

/// The left image with occluded pixels (mask != 0) blended half-and-half with [`OVERLAY_COLOR`].
pub fn occlusion_overlay(left: &RgbImage, mask: &Mask) -> Result<RgbImage> {
    if (left.width() as usize, left.height() as usize) != (mask.width, mask.height) {
        return Err(GeomError::Shape(format!(
            "occlusion overlay: image {}x{}, mask {}x{}",
            left.width(),
            left.height(),
            mask.width,
            mask.height
        )));
    }
    let mut out = left.clone();
    for (px, &m) in out.pixels_mut().zip(&mask.data) {
        if m != 0 {
            for (c, o) in px.0.iter_mut().zip(OVERLAY_COLOR) {
                *c = (*c as u16 + o as u16).div_ceil(2) as u8;
            }
        }
    }
    Ok(out)
}

// ---- legend ----

const BACKGROUND: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [0, 0, 0];
const MARGIN: usize = 8;
/// Rows of the colour bar inside the strip.
const BAR_TOP: usize = 3;
const BAR_ROWS: usize = 10;
const TICK_ROWS: usize = 3;
const LABEL_TOP: usize = BAR_TOP + BAR_ROWS + TICK_ROWS + 2;
const UNIT: &str = "disparity (px)";

/// Columns of the colour bar in a strip of `width`: `(first, last)` inclusive.
fn bar_columns(width: usize) -> (usize, usize) {
    let unit_w = text_width(UNIT);
    (MARGIN, width.saturating_sub(MARGIN + unit_w + MARGIN + 1))
}

/// Column of disparity `d` on the bar.
fn bar_column(width: usize, range: &DisparityRange, d: f32) -> usize {
    let (x0, x1) = bar_columns(width);
    let v = ((d - range.min) / (range.max - range.min)).clamp(0.0, 1.0);
    x0 + (v * (x1 - x0) as f32).round() as usize
}

/// Round tick values inside the range: steps of 1, 2 or 5 times a power of ten, at most `max_ticks`.
pub fn ticks(range: &DisparityRange, max_ticks: usize) -> Vec<f32> {
    let span = (range.max - range.min) as f64;
    let max_ticks = max_ticks.max(2);
    let mut step = 10f64.powf((span / max_ticks as f64).log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0, 20.0, 50.0] {
        let s = step * m;
        if ((span / s).floor() as usize) < max_ticks {
            step = s;
            break;
        }
    }
    let first = (range.min as f64 / step).ceil() as i64;
    let last = (range.max as f64 / step + 1e-9).floor() as i64;
    (first..=last).map(|k| (k as f64 * step) as f32).collect()
}

/// Label of a tick value: as few decimals as the value needs (at most 2).
pub fn tick_label(v: f32) -> String {
    for decimals in 0..2 {
        let s = format!("{v:.decimals$}");
        if (s.parse::<f32>().unwrap_or(f32::NAN) - v).abs() < 1e-4 {
            return s;
        }
    }
    format!("{v:.2}")
}

/// The legend strip, `width x LEGEND_HEIGHT`, as raw RGB bytes.
fn legend_strip(width: usize, range: &DisparityRange) -> Vec<u8> {
    let mut strip = Canvas::new(width, LEGEND_HEIGHT);
    let (x0, x1) = bar_columns(width);
    for x in x0..=x1 {
        let v = (x - x0) as f32 / (x1 - x0).max(1) as f32;
        let c = magma(v);
        for y in BAR_TOP..BAR_TOP + BAR_ROWS {
            strip.put(x, y, c);
        }
    }
    strip.text(x1 + 1 + MARGIN, BAR_TOP + (BAR_ROWS - 7) / 2, UNIT);
    // As many ticks as labels fit: the widest label plus a gap per tick.
    let widest = [range.min, range.max]
        .iter()
        .map(|&v| text_width(&tick_label(v.round())))
        .max()
        .unwrap_or(6)
        + 2 * GLYPH_ADVANCE;
    let max_ticks = ((x1 - x0) / widest).clamp(2, 11);
    let mut last_end = 0usize;
    for t in ticks(range, max_ticks) {
        let x = bar_column(width, range, t);
        for y in BAR_TOP + BAR_ROWS..BAR_TOP + BAR_ROWS + TICK_ROWS {
            strip.put(x, y, INK);
        }
        let label = tick_label(t);
        let w = text_width(&label);
        let left = x.saturating_sub(w / 2).min(width.saturating_sub(w));
        if left >= last_end {
            strip.text(left, LABEL_TOP, &label);
            last_end = left + w + GLYPH_ADVANCE;
        }
    }
    strip.data
}

struct Canvas {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl Canvas {
    fn new(width: usize, height: usize) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&BACKGROUND);
        }
        Self {
            width,
            height,
            data,
        }
    }

    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * 3;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    fn text(&mut self, x: usize, y: usize, s: &str) {
        for (k, ch) in s.chars().enumerate() {
            let rows = glyph(ch);
            for (dy, bits) in rows.iter().enumerate() {
                for dx in 0..5 {
                    if bits & (0x10 >> dx) != 0 {
                        self.put(x + k * GLYPH_ADVANCE + dx, y + dy, INK);
                    }
                }
            }
        }
    }
}

/// Horizontal advance of one character: 5 columns of glyph and 1 of space.
const GLYPH_ADVANCE: usize = 6;

fn text_width(s: &str) -> usize {
    (s.chars().count() * GLYPH_ADVANCE).saturating_sub(1)
}

/// 5x7 glyphs, one byte per row, bit 4 = leftmost column. Unknown characters are blank.
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        '-' => [0, 0, 0, 0x0E, 0, 0, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        'a' => [0, 0, 0x0E, 0x01, 0x0F, 0x11, 0x0F],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F],
        'i' => [0x04, 0, 0x0C, 0x04, 0x04, 0x04, 0x0E],
        'p' => [0, 0, 0x1E, 0x11, 0x1E, 0x10, 0x10],
        'r' => [0, 0, 0x16, 0x19, 0x10, 0x10, 0x10],
        's' => [0, 0, 0x0E, 0x10, 0x0E, 0x01, 0x1E],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06],
        'x' => [0, 0, 0x11, 0x0A, 0x04, 0x0A, 0x11],
        'y' => [0, 0, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        _ => [0; 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn srgb_to_linear(c: u8) -> f64 {
        let c = c as f64 / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    }

    /// Relative luminance (Rec. 709 primaries, linear light).
    fn luminance(c: [u8; 3]) -> f64 {
        0.2126 * srgb_to_linear(c[0])
            + 0.7152 * srgb_to_linear(c[1])
            + 0.0722 * srgb_to_linear(c[2])
    }

    #[test]
    fn luminance_rises_strictly_along_the_map() {
        for i in 1..256 {
            let (a, b) = (luminance(MAGMA[i - 1]), luminance(MAGMA[i]));
            assert!(b > a, "level {i}: luminance {a} -> {b}");
        }
        // Dark to light over the whole range (magma: L* about 0 to 98).
        assert!(luminance(MAGMA[0]) < 0.001 && luminance(MAGMA[255]) > 0.9);
    }

    #[test]
    fn endpoints_and_knots_are_the_published_values() {
        assert_eq!(MAGMA[0], [0, 0, 4]);
        assert_eq!(MAGMA[255], [252, 253, 191]);
        for (k, knot) in MAGMA_KNOTS.iter().enumerate() {
            assert_eq!(MAGMA[knot_entry(k)], *knot, "knot {k}");
        }
        // Between knots the table is the linear interpolation, rounded.
        let mid = MAGMA[4];
        for c in 0..3 {
            let want = (MAGMA_KNOTS[0][c] as f32 + MAGMA_KNOTS[1][c] as f32) / 2.0;
            assert!((mid[c] as f32 - want).abs() <= 0.5, "{mid:?}");
        }
        assert_eq!(magma(0.0), MAGMA[0]);
        assert_eq!(magma(1.0), MAGMA[255]);
        assert_eq!(magma(-3.0), MAGMA[0]);
        assert_eq!(magma(7.0), MAGMA[255]);
        assert_eq!(magma(f32::NAN), NO_VALUE);
        assert!(!MAGMA.contains(&NO_VALUE));
    }

    #[test]
    fn range_maps_linearly_and_clamps() {
        let r = DisparityRange::new(10.0, 74.0).unwrap();
        assert_eq!(r.level(10.0), Some(0));
        assert_eq!(r.level(74.0), Some(255));
        assert_eq!(r.level(42.0), Some(128)); // 32/64 * 255 = 127.5, rounds up
        assert_eq!(r.level(10.0 + 64.0 * 100.0 / 255.0), Some(100));
        assert_eq!(r.level(3.0), Some(0));
        assert_eq!(r.level(500.0), Some(255));
        assert_eq!(r.level(0.0), None);
        assert_eq!(r.level(-1.0), None);
        assert_eq!(r.level(f32::INFINITY), None);
        assert_eq!(r.color(0.0), NO_VALUE);
        assert_eq!(r.color(74.0), MAGMA[255]);
        assert!(DisparityRange::new(5.0, 5.0).is_err());
        assert!(DisparityRange::new(-1.0, 5.0).is_err());
        assert!(DisparityRange::new(0.0, f32::NAN).is_err());
        let mut d = DisparityMap::new(3, 1);
        d.data.copy_from_slice(&[0.0, 10.0, 74.0]);
        let img = colorize(&d, &r);
        assert_eq!(img.get_pixel(0, 0).0, NO_VALUE);
        assert_eq!(img.get_pixel(1, 0).0, MAGMA[0]);
        assert_eq!(img.get_pixel(2, 0).0, MAGMA[255]);
    }

    #[test]
    fn ticks_are_round_and_inside_the_range() {
        let t = ticks(&DisparityRange::up_to(192.0).unwrap(), 8);
        assert_eq!(t, vec![0.0, 50.0, 100.0, 150.0]);
        let t = ticks(&DisparityRange::up_to(192.0).unwrap(), 11);
        assert_eq!(t, (0..10).map(|k| k as f32 * 20.0).collect::<Vec<_>>());
        let t = ticks(&DisparityRange::new(1.5, 3.2).unwrap(), 5);
        assert_eq!(t.len(), 4, "{t:?}"); // 1.5, 2.0, 2.5, 3.0
        assert!((t[0] - 1.5).abs() < 1e-6 && (t[3] - 3.0).abs() < 1e-6);
        assert_eq!(tick_label(150.0), "150");
        assert_eq!(tick_label(2.5), "2.5");
        assert_eq!(tick_label(0.25), "0.25");
    }

    #[test]
    fn legend_has_the_bar_the_ticks_and_the_labels() {
        let (w, h) = (320, 10);
        let range = DisparityRange::up_to(100.0).unwrap();
        let mut d = DisparityMap::new(w, h);
        d.data.fill(50.0);
        let img = disparity_picture(&d, &range, true);
        assert_eq!(
            (img.width() as usize, img.height() as usize),
            (w, h + LEGEND_HEIGHT)
        );
        assert_eq!(img.get_pixel(5, 5).0, range.color(50.0));
        let at = |x: usize, y: usize| img.get_pixel(x as u32, (h + y) as u32).0;
        // The bar runs from the far end of the map to the near end.
        let (x0, x1) = bar_columns(w);
        assert_eq!(at(x0, BAR_TOP), MAGMA[0]);
        assert_eq!(at(x1, BAR_TOP + BAR_ROWS - 1), MAGMA[255]);
        assert_eq!(at(x0 - 1, BAR_TOP), BACKGROUND);
        // A tick mark under 0 and under 100, and the glyphs of "100" centred on the last one.
        let max_ticks = ((x1 - x0) / (text_width("100") + 2 * GLYPH_ADVANCE)).clamp(2, 11);
        let t = ticks(&range, max_ticks);
        assert_eq!(*t.last().unwrap(), 100.0);
        for &v in &t {
            let x = bar_column(w, &range, v);
            assert_eq!(at(x, BAR_TOP + BAR_ROWS), INK, "tick {v}");
        }
        assert_eq!(bar_column(w, &range, 100.0), x1);
        let left = x1 - text_width("100") / 2;
        for (k, ch) in "100".chars().enumerate() {
            for (dy, bits) in glyph(ch).iter().enumerate() {
                for dx in 0..5 {
                    let want = if bits & (0x10 >> dx) != 0 {
                        INK
                    } else {
                        BACKGROUND
                    };
                    assert_eq!(at(left + k * GLYPH_ADVANCE + dx, LABEL_TOP + dy), want);
                }
            }
        }
        // Too narrow for a legend, or none asked for: the plain picture.
        let small = DisparityMap::new(LEGEND_MIN_WIDTH - 1, 4);
        assert_eq!(disparity_picture(&small, &range, true).height(), 4);
        assert_eq!(disparity_picture(&d, &range, false).height() as usize, h);
    }

    #[test]
    fn overlay_tints_only_occluded_pixels() {
        let left = RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]));
        let mut m = Mask::new(3, 2);
        m.set(1, 0, 1);
        let o = occlusion_overlay(&left, &m).unwrap();
        assert_eq!(o.get_pixel(0, 0).0, [10, 20, 30]);
        assert_eq!(o.get_pixel(1, 0).0, [133, 10, 115]);
        assert!(occlusion_overlay(&left, &Mask::new(2, 2)).is_err());
    }
}
