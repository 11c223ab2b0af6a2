//! File formats (ARCHITECTURE.md, "File formats"):
//! - disparity: KITTI 16-bit grey PNG, value = round(d * 256), 0 = no value; PFM is read and written too
//!   (non-finite PFM values and values <= 0 mean "no value" and become 0.0);
//! - occlusion mask: 8-bit grey PNG, 255 = occluded or left-exclusive, 0 = visible in the right view
//!   (in memory 1 / 0, see [`crate::plane::Mask`]); reading treats any value >= 128 as occluded;
//! - images: 8-bit PNG, RGB or grey, through the `image` crate (grey is expanded to RGB);
//! - colourised disparity: the KITTI development kit's colour map (black/blue = far, yellow/white = near);
//!   readable pictures with a fixed range and a legend (magma) are in [`colormap`];
//! - point clouds: binary little-endian PLY with colour, see [`ply`].
//!
//! Every error names the file and what is wrong with it.

pub mod colormap;
pub mod datasets;
pub mod ply;

use std::fs;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use image::{DynamicImage, ImageBuffer, Luma, RgbImage};

use crate::error::{GeomError, Result};
use crate::plane::{DisparityMap, Mask};

/// Largest disparity a KITTI 16-bit PNG can hold.
pub const KITTI_PNG_MAX_DISP: f32 = 65535.0 / 256.0;

fn open_image(path: &Path) -> Result<DynamicImage> {
    if !path.exists() {
        return Err(GeomError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    image::ImageReader::open(path)
        .map_err(|e| GeomError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| GeomError::io(path, e))?
        .decode()
        .map_err(|e| GeomError::Image {
            path: path.into(),
            msg: e.to_string(),
        })
}

fn color_name(img: &DynamicImage) -> String {
    format!("{:?}", img.color())
}

/// Reads a disparity map: PFM when the file starts with `Pf`, otherwise a KITTI 16-bit grey PNG.
pub fn read_disparity(path: impl AsRef<Path>) -> Result<DisparityMap> {
    let path = path.as_ref();
    let mut head = [0u8; 2];
    let is_pfm = fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .map(|_| &head == b"Pf" || &head == b"PF")
        .unwrap_or(false);
    if is_pfm {
        return read_pfm(path);
    }
    match open_image(path)? {
        DynamicImage::ImageLuma16(buf) => Ok(grey_to_plane(buf, |v| v as f32 / 256.0)),
        other => Err(wrong_picture(
            path,
            "not a disparity map: expected a 16-bit grey PNG (KITTI, value = d*256) or PFM",
            &other,
        )),
    }
}

/// The plane of a grey picture's values mapped by `f`.
fn grey_to_plane<P: image::Primitive, T>(
    buf: ImageBuffer<Luma<P>, Vec<P>>,
    f: impl Fn(P) -> T,
) -> crate::plane::Plane<T> {
    let (w, h) = buf.dimensions();
    crate::plane::Plane {
        width: w as usize,
        height: h as usize,
        data: buf.into_raw().into_iter().map(f).collect(),
    }
}

/// The grey picture of a plane's values mapped by `f`.
fn plane_to_grey<P: image::Primitive, T: Copy>(
    path: &Path,
    plane: &crate::plane::Plane<T>,
    f: impl Fn(T) -> P,
) -> Result<ImageBuffer<Luma<P>, Vec<P>>> {
    let raw = plane.data.iter().map(|&v| f(v)).collect();
    ImageBuffer::from_raw(plane.width as u32, plane.height as u32, raw)
        .ok_or_else(|| GeomError::Shape(format!("{}: buffer size", path.display())))
}

/// The error for a picture that is not what `path` must hold: "`not_what`, found COLOUR TYPE".
fn wrong_picture(path: &Path, not_what: &str, found: &DynamicImage) -> GeomError {
    GeomError::format(path, format!("{not_what}, found {}", color_name(found)))
}

/// Writes a KITTI 16-bit PNG; non-finite or non-positive values become 0 (no value), values above
/// [`KITTI_PNG_MAX_DISP`] saturate.
pub fn write_disparity_png(path: impl AsRef<Path>, disp: &DisparityMap) -> Result<()> {
    let path = path.as_ref();
    let buf = plane_to_grey(path, disp, |d| {
        if d.is_finite() && d > 0.0 {
            (d * 256.0).round().clamp(1.0, 65535.0) as u16
        } else {
            0
        }
    })?;
    save(path, DynamicImage::ImageLuma16(buf))
}

fn save(path: &Path, img: DynamicImage) -> Result<()> {
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| GeomError::format(path, format!("cannot write PNG: {e}")))
}

/// Reads an 8-bit grey mask PNG (255 = occluded); any value >= 128 counts as occluded.
pub fn read_mask_png(path: impl AsRef<Path>) -> Result<Mask> {
    let path = path.as_ref();
    match open_image(path)? {
        DynamicImage::ImageLuma8(buf) => Ok(grey_to_plane(buf, |v| u8::from(v >= 128))),
        other => Err(wrong_picture(
            path,
            "not an occlusion mask: expected an 8-bit grey PNG (255 = occluded)",
            &other,
        )),
    }
}

/// Writes a mask as 8-bit grey PNG, 255 where the mask is non-zero.
pub fn write_mask_png(path: impl AsRef<Path>, mask: &Mask) -> Result<()> {
    let path = path.as_ref();
    let buf = plane_to_grey(path, mask, |m| if m != 0 { 255u8 } else { 0 })?;
    save(path, DynamicImage::ImageLuma8(buf))
}

/// Reads an 8-bit RGB or grey PNG as RGB.
pub fn read_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    let img = open_image(path)?;
    match img {
        DynamicImage::ImageRgb8(b) => Ok(b),
        DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageRgba8(_)
        | DynamicImage::ImageLumaA8(_) => Ok(img.to_rgb8()),
        other => Err(GeomError::format(
            path,
            format!(
                "expected an 8-bit RGB or grey image, found {}",
                color_name(&other)
            ),
        )),
    }
}

pub fn write_rgb(path: impl AsRef<Path>, img: &RgbImage) -> Result<()> {
    let path = path.as_ref();
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| GeomError::format(path, format!("cannot write PNG: {e}")))
}

/// Reads a single-channel PFM (`Pf`). Rows are stored bottom to top; a negative scale means little
/// endian. Non-finite and non-positive values become 0.0 (no value).
pub fn read_pfm(path: impl AsRef<Path>) -> Result<DisparityMap> {
    let path = path.as_ref();
    let file = fs::File::open(path).map_err(|e| GeomError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| GeomError::io(path, e))?.len();
    let mut r = BufReader::new(file);
    let bad = |msg: &str| GeomError::format(path, format!("not a valid PFM: {msg}"));
    let mut tokens = Vec::new();
    let mut header_len = 0u64;
    while tokens.len() < 4 {
        let mut line = String::new();
        let n = r.read_line(&mut line).map_err(|e| GeomError::io(path, e))?;
        if n == 0 {
            return Err(bad("truncated header"));
        }
        header_len += n as u64;
        tokens.extend(line.split_whitespace().map(str::to_owned));
    }
    match tokens[0].as_str() {
        "Pf" => {}
        "PF" => {
            return Err(bad(
                "3-channel PFM (PF), a disparity map needs one channel (Pf)",
            ));
        }
        _ => return Err(bad("missing Pf magic")),
    }
    let width: usize = tokens[1].parse().map_err(|_| bad("bad width"))?;
    let height: usize = tokens[2].parse().map_err(|_| bad("bad height"))?;
    let scale: f32 = tokens[3].parse().map_err(|_| bad("bad scale"))?;
    if width == 0 || height == 0 || width.saturating_mul(height) > (1 << 28) {
        return Err(bad("implausible size"));
    }
    // The header's size is checked against the file before allocating: a corrupt header must not
    // make the reader allocate up to 1 GiB.
    let need = (width * height * 4) as u64;
    let have = file_len.saturating_sub(header_len);
    if have < need {
        return Err(bad(&format!(
            "{have} bytes of pixel data, {width}x{height} floats need {need}"
        )));
    }
    let mut bytes = vec![0u8; width * height * 4];
    r.read_exact(&mut bytes)
        .map_err(|_| bad(&format!("pixel data shorter than {width}x{height} floats")))?;
    let little = scale < 0.0;
    let mut data = vec![0f32; width * height];
    for (i, c) in bytes.chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (row, col) = (i / width, i % width);
        data[(height - 1 - row) * width + col] = if v.is_finite() && v > 0.0 { v } else { 0.0 };
    }
    Ok(DisparityMap {
        width,
        height,
        data,
    })
}

/// Writes a single-channel little-endian PFM.
pub fn write_pfm(path: impl AsRef<Path>, disp: &DisparityMap) -> Result<()> {
    let path = path.as_ref();
    let mut out = Vec::with_capacity(disp.data.len() * 4 + 32);
    out.extend_from_slice(format!("Pf\n{} {}\n-1\n", disp.width, disp.height).as_bytes());
    for y in (0..disp.height).rev() {
        for &v in disp.row(y) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    fs::File::create(path)
        .and_then(|mut f| f.write_all(&out))
        .map_err(|e| GeomError::io(path, e))
}

/// Writes the disparity map as a picture: the monotone perceptual colour map of [`colormap`]
/// (magma) over the fixed range `0..max_disp` px, with its legend below the map when the map is
/// wide enough ([`colormap::LEGEND_MIN_WIDTH`]). The picture `gousm infer --color`, the demo's and
/// `gousm-sink --save`'s snapshots share.
pub fn write_color_png(path: impl AsRef<Path>, disp: &DisparityMap, max_disp: f32) -> Result<()> {
    let range = colormap::DisparityRange::up_to(if max_disp > 0.0 { max_disp } else { 1.0 })?;
    write_rgb(path, &colormap::disparity_picture(disp, &range, true))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("gousm-io-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    fn sample() -> DisparityMap {
        let mut d = DisparityMap::new(7, 5);
        for (i, v) in d.data.iter_mut().enumerate() {
            *v = if i % 6 == 0 { 0.0 } else { i as f32 * 1.37 };
        }
        d
    }

    #[test]
    fn kitti_png_round_trip_is_exact_to_1_256() {
        let d = sample();
        let p = tmp("d.png");
        write_disparity_png(&p, &d).unwrap();
        let r = read_disparity(&p).unwrap();
        assert!(r.same_size(&d));
        for (a, b) in d.data.iter().zip(&r.data) {
            assert!((a - b).abs() <= 0.5 / 256.0 + 1e-6, "{a} {b}");
        }
        assert_eq!(r.data[0], 0.0);
    }

    #[test]
    fn pfm_round_trip_exact_and_row_order() {
        let d = sample();
        let p = tmp("d.pfm");
        write_pfm(&p, &d).unwrap();
        assert_eq!(read_disparity(&p).unwrap(), d);
        // Row order: the first stored row is the image's bottom row.
        let bytes = fs::read(&p).unwrap();
        let header_len = "Pf\n7 5\n-1\n".len();
        let first = f32::from_le_bytes(bytes[header_len..header_len + 4].try_into().unwrap());
        assert_eq!(first, d.get(0, 4));
    }

    #[test]
    fn pfm_big_endian_and_infinite_values() {
        let p = tmp("be.pfm");
        let mut bytes = b"Pf\n2 1\n1.0\n".to_vec();
        bytes.extend_from_slice(&3.5f32.to_be_bytes());
        bytes.extend_from_slice(&f32::INFINITY.to_be_bytes());
        fs::write(&p, bytes).unwrap();
        let d = read_pfm(&p).unwrap();
        assert_eq!(d.data, vec![3.5, 0.0]);
    }

    #[test]
    fn pfm_header_larger_than_the_file_is_refused_before_reading() {
        // 16384 x 16384 floats (1 GiB) claimed by a file of a few bytes.
        let p = tmp("huge.pfm");
        let mut bytes = b"Pf\n16384 16384\n-1\n".to_vec();
        bytes.extend_from_slice(&1.0f32.to_le_bytes());
        fs::write(&p, bytes).unwrap();
        let e = read_pfm(&p).unwrap_err().to_string();
        assert!(
            e.contains("huge.pfm") && e.contains("4 bytes of pixel data"),
            "{e}"
        );
        // One float short of a 2x1 map is refused the same way; the exact size is read.
        let mut bytes = b"Pf\n2 1\n-1\n".to_vec();
        bytes.extend_from_slice(&1.0f32.to_le_bytes());
        fs::write(&p, &bytes).unwrap();
        assert!(read_pfm(&p).is_err());
        bytes.extend_from_slice(&2.0f32.to_le_bytes());
        fs::write(&p, &bytes).unwrap();
        assert_eq!(read_pfm(&p).unwrap().data, vec![1.0, 2.0]);
    }

    #[test]
    fn mask_round_trip() {
        let mut m = Mask::new(4, 3);
        m.set(1, 1, 1);
        m.set(3, 2, 1);
        let p = tmp("m.png");
        write_mask_png(&p, &m).unwrap();
        assert_eq!(read_mask_png(&p).unwrap(), m);
    }

    #[test]
    fn rgb_where_disparity_expected_is_a_clear_error() {
        let p = tmp("rgb.png");
        write_rgb(&p, &RgbImage::new(4, 4)).unwrap();
        let e = read_disparity(&p).unwrap_err().to_string();
        assert!(e.contains("rgb.png") && e.contains("16-bit"), "{e}");
        let e = read_mask_png(tmp("d16.png").as_path());
        assert!(e.is_err());
    }

    #[test]
    fn missing_and_corrupt_files_name_the_file() {
        let e = read_disparity(tmp("nope.png")).unwrap_err().to_string();
        assert!(e.contains("nope.png"), "{e}");
        let p = tmp("junk.png");
        fs::write(&p, b"this is not a png").unwrap();
        let e = read_rgb(&p).unwrap_err().to_string();
        assert!(e.contains("junk.png"), "{e}");
        let p = tmp("short.pfm");
        fs::write(&p, b"Pf\n10 10\n-1\n1234").unwrap();
        let e = read_disparity(&p).unwrap_err().to_string();
        assert!(e.contains("short.pfm") && e.contains("PFM"), "{e}");
    }

    #[test]
    fn colour_png_is_the_magma_picture_over_the_fixed_range() {
        let mut d = DisparityMap::new(200, 3);
        d.data[1] = 10.0;
        d.data[2] = 50.0; // beyond the range: the near end
        let p = tmp("colour.png");
        write_color_png(&p, &d, 20.0).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        let range = colormap::DisparityRange::up_to(20.0).unwrap();
        assert_eq!(img, colormap::disparity_picture(&d, &range, true));
        assert!(img.height() > 3, "no legend");
        assert_eq!(img.get_pixel(0, 0).0, colormap::NO_VALUE);
        assert_eq!(img.get_pixel(1, 0).0, colormap::magma(0.5));
        assert_eq!(img.get_pixel(2, 0).0, colormap::magma(1.0));
    }
}
