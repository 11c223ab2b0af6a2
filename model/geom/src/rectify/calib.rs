//! Stereo calibration files: KITTI's `calib_cam_to_cam.txt` and OpenCV's `cv::FileStorage` YAML.
//!
//! **KITTI** (`key: numbers` lines, row-major matrices): per camera `i` of `00`..`03` the image
//! size `S_0i` (width height), `K_0i` (3x3), `D_0i` (k1 k2 p1 p2 k3), the pose `R_0i` (3x3),
//! `T_0i` (3) mapping camera-0 coordinates into camera `i` (`X_i = R_0i X_0 + T_0i`), and the
//! rectification `S_rect_0i`, `R_rect_0i` (camera `i` into the common rectified frame) and
//! `P_rect_0i` (3x4). A pair `(a, b)` is read as left camera `a`, right camera `b`: `K`, `D` of
//! each, `R = R_0b R_0a^T`, `T = T_0b - R T_0a`; the file's rectification `R_rect_0a`, `R_rect_0b`,
//! `P_rect_0a`, `P_rect_0b` is used when all four are present (as OpenCV's `R1, R2, P1, P2`).
//! The default pair is the colour cameras `02`, `03` when the file has them, else `00`, `01`.
//!
//! **OpenCV** (`%YAML:1.0`, matrices as `!!opencv-matrix` with `rows`, `cols`, `dt`, `data`), as
//! written by the `stereoCalibrate` / `stereoRectify` samples: `K1` (or `M1`, `cameraMatrix1`),
//! `D1` (or `distCoeffs1`), `K2`, `D2`, then `R` (3x3) and `T` (3x1) and/or `R1`, `R2` (3x3),
//! `P1`, `P2` (3x4). The image size, when present: `image_width` and `image_height`, or
//! `imageSize` / `image_size` as `[width, height]`. Other keys (`Q`, `E`, `F`, ...) are ignored.
//!
//! Every error names the file and the field.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glam::{DMat3, DVec3};

use super::{Camera, Distortion, Rectification, StereoCalib, projection_matrix3};
use crate::error::{GeomError, Result};

/// Which file format a calibration is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CalibFormat {
    Kitti,
    OpenCv,
}

/// Guesses the format from the content: OpenCV's YAML header or matrix tag, else KITTI.
pub fn detect_format(text: &str) -> CalibFormat {
    if text.trim_start().starts_with("%YAML") || text.contains("!!opencv-matrix") {
        CalibFormat::OpenCv
    } else {
        CalibFormat::Kitti
    }
}

/// Reads a calibration file of either format; `kitti_pair` picks the KITTI cameras (ignored for
/// OpenCV files).
pub fn read_calib(path: impl AsRef<Path>, kitti_pair: Option<(u8, u8)>) -> Result<StereoCalib> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| GeomError::io(path, e))?;
    match detect_format(&text) {
        CalibFormat::OpenCv => parse_opencv(&text, path),
        CalibFormat::Kitti => parse_kitti(&text, path, kitti_pair),
    }
}

fn rm3(v: &[f64]) -> DMat3 {
    DMat3::from_cols_array(&[v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]]).transpose()
}

fn rows(m: &DMat3) -> [f64; 9] {
    m.transpose().to_cols_array()
}

fn p34(v: &[f64]) -> [[f64; 4]; 3] {
    [
        [v[0], v[1], v[2], v[3]],
        [v[4], v[5], v[6], v[7]],
        [v[8], v[9], v[10], v[11]],
    ]
}

/// Checks a camera matrix: finite, positive focal lengths, last row `0 0 1`.
fn camera(path: &Path, field: &str, k: &[f64], d: &[f64], dfield: &str) -> Result<Camera> {
    let bad = |f: &str, msg: String| GeomError::format(path, format!("{f}: {msg}"));
    let ok = k.iter().all(|v| v.is_finite())
        && k[0] > 0.0
        && k[4] > 0.0
        && k[3] == 0.0
        && k[6] == 0.0
        && k[7] == 0.0
        && k[8] == 1.0;
    if !ok {
        return Err(bad(
            field,
            "not a camera matrix [fx s cx; 0 fy cy; 0 0 1] with fx, fy > 0".into(),
        ));
    }
    if !d.iter().all(|v| v.is_finite()) {
        return Err(bad(dfield, "non-finite coefficient".into()));
    }
    let dist = Distortion::from_coefficients(d).map_err(|m| bad(dfield, m))?;
    Ok(Camera { k: rm3(k), dist })
}

fn check_finite(path: &Path, field: &str, v: &[f64]) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(GeomError::format(
            path,
            format!("{field}: non-finite value"),
        ))
    }
}

fn size_of(path: &Path, field: &str, v: &[f64]) -> Result<(usize, usize)> {
    let ok = |x: f64| (2.0..=65536.0).contains(&x) && x.fract() == 0.0;
    if v.len() == 2 && ok(v[0]) && ok(v[1]) {
        Ok((v[0] as usize, v[1] as usize))
    } else {
        Err(GeomError::format(
            path,
            format!("{field}: expected an image size (two whole numbers 2..65536), found {v:?}"),
        ))
    }
}

// ---- KITTI ----

struct KittiFile<'a> {
    path: &'a Path,
    fields: HashMap<&'a str, &'a str>,
}

impl<'a> KittiFile<'a> {
    fn has(&self, key: &str) -> bool {
        self.fields.contains_key(key)
    }

    fn numbers(&self, key: &str, n: usize) -> Result<Option<Vec<f64>>> {
        let Some(text) = self.fields.get(key) else {
            return Ok(None);
        };
        let bad = |msg: String| GeomError::format(self.path, format!("{key}: {msg}"));
        let v = text
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| bad(format!("{t:?} is not a number")))
            })
            .collect::<Result<Vec<_>>>()?;
        if v.len() != n {
            return Err(bad(format!("expected {n} numbers, found {}", v.len())));
        }
        Ok(Some(v))
    }

    fn need(&self, key: &str, n: usize) -> Result<Vec<f64>> {
        self.numbers(key, n)?
            .ok_or_else(|| GeomError::format(self.path, format!("{key}: missing")))
    }
}

/// Parses KITTI's `calib_cam_to_cam.txt` for cameras `pair` (left, right), default `(2, 3)` when
/// present, else `(0, 1)`.
pub fn parse_kitti(text: &str, path: &Path, pair: Option<(u8, u8)>) -> Result<StereoCalib> {
    let mut fields = HashMap::new();
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(':') {
            fields.insert(k.trim(), v.trim());
        }
    }
    let f = KittiFile { path, fields };
    let (a, b) = match pair {
        Some(p) => p,
        None if f.has("K_02") && f.has("K_03") => (2, 3),
        None => (0, 1),
    };
    if a > 3 || b > 3 || a == b {
        return Err(GeomError::Invalid(format!(
            "KITTI cameras {a}, {b}: two different cameras of 0..3"
        )));
    }
    let key = |name: &str, c: u8| format!("{name}_0{c}");
    if !f.has(&key("K", a)) && !f.has(&key("K", b)) && !f.has("K_00") {
        return Err(GeomError::format(
            path,
            "not a KITTI calib_cam_to_cam.txt or OpenCV YAML file (no K_00 and no %YAML header)",
        ));
    }
    let (sa, sb) = (key("S", a), key("S", b));
    let size_a = size_of(path, &sa, &f.need(&sa, 2)?)?;
    let size_b = size_of(path, &sb, &f.need(&sb, 2)?)?;
    if size_a != size_b {
        return Err(GeomError::format(
            path,
            format!(
                "{sb}: {}x{} differs from {sa}: {}x{}",
                size_b.0, size_b.1, size_a.0, size_a.1
            ),
        ));
    }
    let cam = |c: u8| -> Result<Camera> {
        let (kf, df) = (key("K", c), key("D", c));
        camera(path, &kf, &f.need(&kf, 9)?, &f.need(&df, 5)?, &df)
    };
    let pose = |c: u8| -> Result<(DMat3, DVec3)> {
        let (rf, tf) = (key("R", c), key("T", c));
        let r = f.need(&rf, 9)?;
        let t = f.need(&tf, 3)?;
        check_finite(path, &rf, &r)?;
        check_finite(path, &tf, &t)?;
        Ok((rm3(&r), DVec3::new(t[0], t[1], t[2])))
    };
    let (ra, ta) = pose(a)?;
    let (rb, tb) = pose(b)?;
    let r = rb * ra.transpose();
    let t = tb - r * ta;
    let rect_fields = [
        key("R_rect", a),
        key("R_rect", b),
        key("P_rect", a),
        key("P_rect", b),
    ];
    let rectification = if rect_fields.iter().all(|k| f.has(k)) {
        let r1 = f.need(&rect_fields[0], 9)?;
        let r2 = f.need(&rect_fields[1], 9)?;
        let p1 = f.need(&rect_fields[2], 12)?;
        let p2 = f.need(&rect_fields[3], 12)?;
        for (k, v) in rect_fields.iter().zip([&r1, &r2, &p1, &p2]) {
            check_finite(path, k, v)?;
        }
        Some(Rectification {
            r1: rm3(&r1),
            r2: rm3(&r2),
            p1: p34(&p1),
            p2: p34(&p2),
        })
    } else {
        None
    };
    let rectified_size = match (rectification.is_some(), f.numbers(&key("S_rect", a), 2)?) {
        (true, Some(v)) => Some(size_of(path, &key("S_rect", a), &v)?),
        _ => None,
    };
    let calib = StereoCalib {
        left: cam(a)?,
        right: cam(b)?,
        extrinsics: Some((r, t)),
        image_size: Some(size_a),
        rectified_size,
        rectification,
        source: path.into(),
        size_field: sa,
    };
    if let Some(rect) = &calib.rectification {
        check_projection(path, &rect_fields[2], &rect.p1)?;
        check_projection(path, &rect_fields[3], &rect.p2)?;
    }
    Ok(calib)
}

fn check_projection(path: &Path, field: &str, p: &[[f64; 4]; 3]) -> Result<()> {
    let k = projection_matrix3(p);
    if k.determinant().abs() < 1e-9 || p[0][0] <= 0.0 || p[1][1] <= 0.0 {
        return Err(GeomError::format(
            path,
            format!("{field}: not a projection [f 0 cx tx; 0 f cy 0; 0 0 1 0] with f > 0"),
        ));
    }
    Ok(())
}

fn kitti_line(out: &mut String, key: &str, v: &[f64]) {
    let _ = write!(out, "{key}:");
    for x in v {
        let _ = write!(out, " {x:e}");
    }
    out.push('\n');
}

/// Writes `calib` as a KITTI `calib_cam_to_cam.txt` with cameras `00` (left, the reference) and
/// `01` (right); the rectification too when it has one. Reads back exactly with pair `(0, 1)`.
pub fn write_kitti(calib: &StereoCalib) -> Result<String> {
    let size = calib.image_size.ok_or_else(|| {
        GeomError::Invalid("KITTI calibration needs the image size (S_0i)".into())
    })?;
    let (r, t) = calib.extrinsics.ok_or_else(|| {
        GeomError::Invalid("KITTI calibration needs the pose R, T of the right camera".into())
    })?;
    let mut out = String::from("calib_time: written by gousm\n");
    let s = [size.0 as f64, size.1 as f64];
    let poses = [(DMat3::IDENTITY, DVec3::ZERO), (r, t)];
    for (i, (cam, (rr, tt))) in [&calib.left, &calib.right]
        .into_iter()
        .zip(poses)
        .enumerate()
    {
        kitti_line(&mut out, &format!("S_0{i}"), &s);
        kitti_line(&mut out, &format!("K_0{i}"), &rows(&cam.k));
        kitti_line(&mut out, &format!("D_0{i}"), &cam.dist.coefficients());
        kitti_line(&mut out, &format!("R_0{i}"), &rows(&rr));
        kitti_line(&mut out, &format!("T_0{i}"), &tt.to_array());
        if let Some(rect) = &calib.rectification {
            let rs = calib.rectified_size.unwrap_or(size);
            let (rot, p) = if i == 0 {
                (rect.r1, rect.p1)
            } else {
                (rect.r2, rect.p2)
            };
            kitti_line(
                &mut out,
                &format!("S_rect_0{i}"),
                &[rs.0 as f64, rs.1 as f64],
            );
            kitti_line(&mut out, &format!("R_rect_0{i}"), &rows(&rot));
            kitti_line(&mut out, &format!("P_rect_0{i}"), p.as_flattened());
        }
    }
    Ok(out)
}

// ---- OpenCV FileStorage YAML ----

#[derive(Clone, Debug)]
enum Node {
    Scalar(String),
    Numbers(Vec<f64>),
    Matrix {
        rows: usize,
        cols: usize,
        data: Vec<f64>,
    },
}

fn parse_numbers(path: &Path, key: &str, text: &str) -> Result<Vec<f64>> {
    let inner = text.trim().trim_start_matches('[').trim_end_matches(']');
    inner
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| GeomError::format(path, format!("{key}: {t:?} is not a number")))
        })
        .collect()
}

/// Reads a bracketed list starting at `first` (the text after the key), taking further lines
/// from `lines` until the closing `]`.
fn bracketed<'a>(
    path: &Path,
    key: &str,
    first: &str,
    lines: &mut std::iter::Peekable<impl Iterator<Item = (usize, &'a str)>>,
) -> Result<Vec<f64>> {
    let mut text = first.to_string();
    while !text.contains(']') {
        match lines.next() {
            Some((_, l)) => {
                text.push(' ');
                text.push_str(l.trim());
            }
            None => {
                return Err(GeomError::format(
                    path,
                    format!("{key}: list without closing ]"),
                ));
            }
        }
    }
    parse_numbers(path, key, &text)
}

fn parse_yaml(text: &str, path: &Path) -> Result<HashMap<String, Node>> {
    let mut nodes = HashMap::new();
    let mut lines = text.lines().enumerate().peekable();
    while let Some((n, line)) = lines.next() {
        let t = line.trim_end();
        let trimmed = t.trim_start();
        if trimmed.is_empty() || trimmed.starts_with('#') || t.starts_with('%') || t == "---" {
            continue;
        }
        if t.starts_with(char::is_whitespace) {
            // An indented line outside a matrix: part of a structure we do not read.
            continue;
        }
        let Some((key, rest)) = t.split_once(':') else {
            return Err(GeomError::format(
                path,
                format!("line {}: expected `key: value`, found {t:?}", n + 1),
            ));
        };
        let (key, rest) = (key.trim().to_string(), rest.trim());
        let node = if rest.starts_with("!!opencv-matrix") {
            let (mut rows, mut cols, mut data) = (None, None, None);
            while let Some(&(_, l)) = lines.peek() {
                if !l.starts_with(char::is_whitespace) || l.trim().is_empty() {
                    break;
                }
                lines.next();
                let Some((k, v)) = l.trim().split_once(':') else {
                    continue;
                };
                let field = format!("{key}.{}", k.trim());
                match k.trim() {
                    "rows" | "cols" => {
                        let x = v.trim().parse::<usize>().map_err(|_| {
                            GeomError::format(path, format!("{field}: not a whole number"))
                        })?;
                        if k.trim() == "rows" {
                            rows = Some(x);
                        } else {
                            cols = Some(x);
                        }
                    }
                    "data" => data = Some(bracketed(path, &field, v, &mut lines)?),
                    _ => {}
                }
            }
            let missing = |f: &str| GeomError::format(path, format!("{key}.{f}: missing"));
            let (rows, cols) = (
                rows.ok_or_else(|| missing("rows"))?,
                cols.ok_or_else(|| missing("cols"))?,
            );
            let data = data.ok_or_else(|| missing("data"))?;
            if data.len() != rows * cols {
                return Err(GeomError::format(
                    path,
                    format!(
                        "{key}.data: {} numbers for a {rows}x{cols} matrix",
                        data.len()
                    ),
                ));
            }
            Node::Matrix { rows, cols, data }
        } else if rest.starts_with('[') {
            Node::Numbers(bracketed(path, &key, rest, &mut lines)?)
        } else {
            Node::Scalar(rest.trim_matches('"').to_string())
        };
        nodes.insert(key, node);
    }
    Ok(nodes)
}

struct YamlFile<'a> {
    path: &'a Path,
    nodes: HashMap<String, Node>,
}

impl YamlFile<'_> {
    /// The first of `names` present, as `rows x cols` numbers; `shapes` lists the accepted shapes
    /// (a vector may be a row or a column). `Ok(None)` when absent.
    fn matrix(&self, names: &[&str], shapes: &[(usize, usize)]) -> Result<Option<Vec<f64>>> {
        let Some((name, node)) = names
            .iter()
            .find_map(|n| self.nodes.get(*n).map(|node| (*n, node)))
        else {
            return Ok(None);
        };
        let bad = |msg: String| GeomError::format(self.path, format!("{name}: {msg}"));
        let (r, c, data) = match node {
            Node::Matrix { rows, cols, data } => (*rows, *cols, data.clone()),
            Node::Numbers(v) => (1, v.len(), v.clone()),
            Node::Scalar(s) => return Err(bad(format!("expected a matrix, found {s:?}"))),
        };
        let fits = shapes
            .iter()
            .any(|&(sr, sc)| (r, c) == (sr, sc) || (sc == 0 && (r == 1 || c == 1)));
        if !fits {
            let want: Vec<String> = shapes
                .iter()
                .map(|&(a, b)| {
                    if b == 0 {
                        "a vector".into()
                    } else {
                        format!("{a}x{b}")
                    }
                })
                .collect();
            return Err(bad(format!(
                "{r}x{c} matrix, expected {}",
                want.join(" or ")
            )));
        }
        if !data.iter().all(|v| v.is_finite()) {
            return Err(bad("non-finite value".into()));
        }
        Ok(Some(data))
    }

    fn need(&self, names: &[&str], shapes: &[(usize, usize)]) -> Result<Vec<f64>> {
        self.matrix(names, shapes)?
            .ok_or_else(|| GeomError::format(self.path, format!("{}: missing", names[0])))
    }

    fn scalar(&self, name: &str) -> Result<Option<f64>> {
        match self.nodes.get(name) {
            None => Ok(None),
            Some(Node::Scalar(s)) => s.parse::<f64>().map(Some).map_err(|_| {
                GeomError::format(self.path, format!("{name}: {s:?} is not a number"))
            }),
            Some(_) => Err(GeomError::format(
                self.path,
                format!("{name}: expected a number"),
            )),
        }
    }
}

/// Reads the calibration a command was given: one file of either format ([`read_calib`]), or
/// several OpenCV YAML files that together hold one ([`read_opencv_files`]).
pub fn read_calib_files(
    paths: &[impl AsRef<Path>],
    kitti_pair: Option<(u8, u8)>,
) -> Result<StereoCalib> {
    match paths {
        [] => Err(GeomError::Invalid("no calibration file given".into())),
        [one] => read_calib(one, kitti_pair),
        several => read_opencv_files(&several.iter().map(AsRef::as_ref).collect::<Vec<_>>()),
    }
}

/// Parses a KITTI camera pair given on a command line, `A,B` (left, right; two different
/// cameras of `0..=3`), such as `2,3`.
pub fn parse_camera_pair(s: &str) -> std::result::Result<(u8, u8), String> {
    let bad = || format!("{s:?}: expected two camera numbers 0..3 such as 2,3");
    let (a, b) = s.split_once(',').ok_or_else(bad)?;
    let a: u8 = a.trim().parse().map_err(|_| bad())?;
    let b: u8 = b.trim().parse().map_err(|_| bad())?;
    if a > 3 || b > 3 || a == b {
        return Err(bad());
    }
    Ok((a, b))
}

/// Parses OpenCV's stereo calibration YAML (see the module doc for the keys).
pub fn parse_opencv(text: &str, path: &Path) -> Result<StereoCalib> {
    from_yaml(YamlFile {
        path,
        nodes: parse_yaml(text, path)?,
    })
}

/// Reads OpenCV YAML files that together hold one calibration, such as the `intrinsics.yml`
/// (`M1 D1 M2 D2`) and `extrinsics.yml` (`R T R1 R2 P1 P2`) of OpenCV's stereo calibration
/// sample. A key in two files is an error (the first in alphabetical order is named); messages
/// name the files joined by ` + `.
pub fn read_opencv_files(paths: &[&Path]) -> Result<StereoCalib> {
    let joined: PathBuf = paths
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(" + ")
        .into();
    let mut nodes = HashMap::new();
    for &path in paths {
        let text = std::fs::read_to_string(path).map_err(|e| GeomError::io(path, e))?;
        if detect_format(&text) != CalibFormat::OpenCv {
            return Err(GeomError::format(
                path,
                "not an OpenCV YAML file (several --calib files must all be OpenCV YAML)",
            ));
        }
        let mut file: Vec<_> = parse_yaml(&text, path)?.into_iter().collect();
        file.sort_by(|a, b| a.0.cmp(&b.0));
        for (k, v) in file {
            if nodes.insert(k.clone(), v).is_some() {
                return Err(GeomError::format(
                    &joined,
                    format!("{k}: in more than one file"),
                ));
            }
        }
    }
    from_yaml(YamlFile {
        path: &joined,
        nodes,
    })
}

fn from_yaml(f: YamlFile<'_>) -> Result<StereoCalib> {
    let path = f.path;
    const K1: [&str; 3] = ["K1", "M1", "cameraMatrix1"];
    const K2: [&str; 3] = ["K2", "M2", "cameraMatrix2"];
    // A camera from its matrix and its distortion, each under any of its names in OpenCV's files.
    let yaml_camera = |k_names: &[&str], d_names: &[&str]| -> Result<Camera> {
        let k = f.need(k_names, &[(3, 3)])?;
        let d = f.need(d_names, &[(1, 0)])?;
        camera(path, k_names[0], &k, &d, d_names[0])
    };
    let left = yaml_camera(&K1, &["D1", "distCoeffs1"])?;
    let right = yaml_camera(&K2, &["D2", "distCoeffs2"])?;
    let r = f.matrix(&["R"], &[(3, 3)])?;
    let t = f.matrix(&["T"], &[(3, 1), (1, 3)])?;
    let extrinsics = match (r, t) {
        (Some(r), Some(t)) => Some((rm3(&r), DVec3::new(t[0], t[1], t[2]))),
        (Some(_), None) => return Err(GeomError::format(path, "T: missing (R is present)")),
        (None, Some(_)) => return Err(GeomError::format(path, "R: missing (T is present)")),
        (None, None) => None,
    };
    let rect_names = ["R1", "R2", "P1", "P2"];
    let present: Vec<bool> = rect_names
        .iter()
        .map(|n| f.nodes.contains_key(*n))
        .collect();
    let rectification = if present.iter().all(|&p| p) {
        let p1 = p34(&f.need(&["P1"], &[(3, 4)])?);
        let p2 = p34(&f.need(&["P2"], &[(3, 4)])?);
        check_projection(path, "P1", &p1)?;
        check_projection(path, "P2", &p2)?;
        Some(Rectification {
            r1: rm3(&f.need(&["R1"], &[(3, 3)])?),
            r2: rm3(&f.need(&["R2"], &[(3, 3)])?),
            p1,
            p2,
        })
    } else if let Some(i) = present.iter().position(|&p| p) {
        let missing = rect_names[present.iter().position(|&p| !p).unwrap_or(0)];
        return Err(GeomError::format(
            path,
            format!(
                "{missing}: missing ({} is present: R1, R2, P1, P2 go together)",
                rect_names[i]
            ),
        ));
    } else {
        None
    };
    if extrinsics.is_none() && rectification.is_none() {
        return Err(GeomError::format(
            path,
            "R, T: missing (and no rectification R1, R2, P1, P2 either)",
        ));
    }
    let (image_size, size_field) = match (f.scalar("image_width")?, f.scalar("image_height")?) {
        (Some(w), Some(h)) => (
            Some(size_of(path, "image_width, image_height", &[w, h])?),
            "image_width, image_height",
        ),
        (Some(_), None) => return Err(GeomError::format(path, "image_height: missing")),
        (None, Some(_)) => return Err(GeomError::format(path, "image_width: missing")),
        (None, None) => match ["imageSize", "image_size"]
            .iter()
            .find(|n| f.nodes.contains_key(**n))
        {
            Some(&n) => (Some(size_of(path, n, &f.need(&[n], &[(1, 0)])?)?), n),
            None => (None, "image size"),
        },
    };
    Ok(StereoCalib {
        left,
        right,
        extrinsics,
        image_size,
        rectified_size: None,
        rectification,
        source: path.into(),
        size_field: size_field.into(),
    })
}

fn yaml_matrix(out: &mut String, key: &str, rows: usize, cols: usize, v: &[f64]) {
    let _ = writeln!(
        out,
        "{key}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d"
    );
    let data: Vec<String> = v.iter().map(|x| format!("{x:e}")).collect();
    let _ = writeln!(out, "   data: [ {} ]", data.join(", "));
}

/// Writes `calib` as OpenCV FileStorage YAML (`K1 D1 K2 D2`, `R T` and `R1 R2 P1 P2` when present,
/// `image_width`/`image_height` when known). Reads back exactly.
pub fn write_opencv(calib: &StereoCalib) -> String {
    let mut out = String::from("%YAML:1.0\n---\n");
    if let Some((w, h)) = calib.image_size {
        let _ = writeln!(out, "image_width: {w}\nimage_height: {h}");
    }
    yaml_matrix(&mut out, "K1", 3, 3, &rows(&calib.left.k));
    yaml_matrix(&mut out, "D1", 1, 5, &calib.left.dist.coefficients());
    yaml_matrix(&mut out, "K2", 3, 3, &rows(&calib.right.k));
    yaml_matrix(&mut out, "D2", 1, 5, &calib.right.dist.coefficients());
    if let Some((r, t)) = &calib.extrinsics {
        yaml_matrix(&mut out, "R", 3, 3, &rows(r));
        yaml_matrix(&mut out, "T", 3, 1, &t.to_array());
    }
    if let Some(rect) = &calib.rectification {
        yaml_matrix(&mut out, "R1", 3, 3, &rows(&rect.r1));
        yaml_matrix(&mut out, "R2", 3, 3, &rows(&rect.r2));
        yaml_matrix(&mut out, "P1", 3, 4, rect.p1.as_flattened());
        yaml_matrix(&mut out, "P2", 3, 4, rect.p2.as_flattened());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file in KITTI's layout (two cameras; values of the size of KITTI's raw recordings).
    const KITTI: &str = "calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_01: 1.392000e+03 5.120000e+02
K_01: 9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 2.455590e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_01: -3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02
R_01: 9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 -8.421873e-03 3.067156e-02 8.998467e-03 9.994890e-01
T_01: -5.370000e-01 4.822061e-03 -1.252488e-02
S_rect_01: 1.242000e+03 3.750000e+02
R_rect_01: 9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 4.418952e-03 -2.335503e-02 -4.210612e-03 9.997184e-01
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
";

    fn p() -> &'static Path {
        Path::new("calib_cam_to_cam.txt")
    }

    #[test]
    fn kitti_file_reads_pair_0_1_with_its_rectification() {
        assert_eq!(detect_format(KITTI), CalibFormat::Kitti);
        let c = parse_kitti(KITTI, p(), None).unwrap();
        assert_eq!(c.image_size, Some((1392, 512)));
        assert_eq!(c.rectified_size, Some((1242, 375)));
        assert_eq!(c.left.k.x_axis.x, 9.842439e+02);
        assert_eq!(c.left.k.z_axis.y, 2.331966e+02);
        assert_eq!(c.right.dist.k3, -5.314062e-02);
        let (r, t) = c.extrinsics.unwrap();
        assert_eq!(
            t,
            DVec3::new(-5.370000e-01, 4.822061e-03, -1.252488e-02)
                - r * DVec3::new(2.573699e-16, -1.059758e-16, 1.614870e-16)
        );
        let rig = super::super::RectifiedRig::of(&c.rectification.unwrap(), (1242, 375));
        assert!((rig.baseline_m - 3.875744e+02 / 7.215377e+02).abs() < 1e-12);
        assert_eq!(c.size_field, "S_00");
    }

    #[test]
    fn kitti_errors_name_the_field() {
        let e = |text: &str| parse_kitti(text, p(), None).unwrap_err().to_string();
        let msg = e(&KITTI.replace("K_01: 9.895267e+02 ", "K_01: "));
        assert_eq!(
            msg,
            "calib_cam_to_cam.txt: K_01: expected 9 numbers, found 8"
        );
        let msg = e(&KITTI.replace("D_00: -3.728755e-01", "D_00: abc"));
        assert!(msg.contains("D_00: \"abc\" is not a number"), "{msg}");
        let msg = e(&KITTI.replace("T_01", "X_01"));
        assert_eq!(msg, "calib_cam_to_cam.txt: T_01: missing");
        let msg = e(&KITTI.replace("S_01: 1.392000e+03", "S_01: 1.242000e+03"));
        assert!(msg.contains("S_01: 1242x512 differs from S_00"), "{msg}");
        let msg = e("hello: world\n");
        assert!(msg.contains("not a KITTI"), "{msg}");
        assert!(
            parse_kitti(KITTI, p(), Some((2, 3)))
                .unwrap_err()
                .to_string()
                .contains("S_02: missing")
        );
    }

    #[test]
    fn opencv_yaml_as_the_samples_write_it() {
        let text = "%YAML:1.0
---
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.3480326845051309e+02, 0., 3.3568643204394891e+02, 0.,
       5.3480326845051309e+02, 2.4066183054066337e+02, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -2.7723e-01, 5.5e-02, 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.34e+02, 0., 3.3e+02, 0., 5.34e+02, 2.5e+02, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -2.8e-01, 9.0e-02, 1.0e-03, 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -3.33, 0.04, -0.01 ]
Q: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 0., 1., 0., 0., 1., 0. ]
imageSize: [ 640, 480 ]
";
        let path = Path::new("stereo.yml");
        assert_eq!(detect_format(text), CalibFormat::OpenCv);
        let c = parse_opencv(text, path).unwrap();
        assert_eq!(c.left.k.x_axis.x, 5.348_032_684_505_131e2);
        assert_eq!(c.left.k.z_axis.y, 240.661_830_540_663_37);
        assert_eq!(c.left.dist.k1, -2.7723e-01);
        assert_eq!(c.right.dist.p1, 1.0e-03);
        assert_eq!(c.extrinsics.unwrap().1, DVec3::new(-3.33, 0.04, -0.01));
        assert_eq!(c.image_size, Some((640, 480)));
        assert!(c.rectification.is_none());
        let e = |t: String| parse_opencv(&t, path).unwrap_err().to_string();
        assert_eq!(e(text.replace("M2:", "X2:")), "stereo.yml: K2: missing");
        assert!(
            e(text.replace("rows: 3\n   cols: 1", "rows: 2\n   cols: 1"))
                .contains("T.data: 3 numbers for a 2x1 matrix")
        );
        assert!(e(text.replace("-3.33", "x")).contains("T.data: \"x\" is not a number"));
        assert!(e(text.replace("T:", "U:")).contains("T: missing (R is present)"));
        assert!(e(format!("{text}P1: [ 1, 2 ]\n")).contains("R1: missing (P1 is present"));
        assert!(
            e(text.replace("0., 0., 1. ]\nD1", "0., 0., 2. ]\nD1"))
                .contains("K1: not a camera matrix")
        );

        // The sample's two files: intrinsics (M1 D1 M2 D2) and extrinsics (R T ...).
        let dir = std::env::temp_dir().join(format!("gousm-calib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let at = text.find("R: !!opencv-matrix").unwrap();
        let (intr, extr) = (dir.join("intrinsics.yml"), dir.join("extrinsics.yml"));
        std::fs::write(&intr, &text[..at]).unwrap();
        std::fs::write(&extr, format!("%YAML:1.0\n---\n{}", &text[at..])).unwrap();
        let two = read_opencv_files(&[&intr, &extr]).unwrap();
        assert_eq!(
            (two.left, two.right, two.extrinsics),
            (c.left, c.right, c.extrinsics)
        );
        assert_eq!(two.image_size, Some((640, 480)));
        let e = read_opencv_files(&[&intr, &intr]).unwrap_err().to_string();
        assert!(
            e.contains("intrinsics.yml + ") && e.contains("D1: in more than one file"),
            "{e}"
        );
        let e = read_opencv_files(&[&intr]).unwrap_err().to_string();
        assert!(
            e.ends_with(
                "intrinsics.yml: R, T: missing (and no rectification R1, R2, P1, P2 either)"
            ),
            "{e}"
        );
    }
}
