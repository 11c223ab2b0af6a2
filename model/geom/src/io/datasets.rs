//! Dataset readers: lists of stereo pairs (paths only; decoding is the caller's job, so a loader
//! thread can read ahead).
//!
//! Layouts understood:
//! - KITTI 2015 training: `image_2/*_10.png`, `image_3/*_10.png`, GT `disp_occ_0/` (all pixels) and
//!   `disp_noc_0/` (non-occluded);
//! - KITTI 2012 training: `colored_0/*_10.png`, `colored_1/*_10.png`, GT `disp_occ/`, `disp_noc/`;
//! - KITTI raw drive: `image_02/data/*.png`, `image_03/data/*.png` (no GT);
//! - a plain folder: `left/*.png` and `right/*.png` matched by file name, optional GT in `disp/`
//!   and occlusion masks in `occ/` (the layout `gousm synth` writes).

use std::path::{Path, PathBuf};

use crate::error::{GeomError, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct StereoPairPaths {
    pub left: PathBuf,
    pub right: PathBuf,
    /// Ground-truth disparity over all pixels (KITTI `disp_occ`), if the dataset has it.
    pub gt: Option<PathBuf>,
    /// Ground-truth disparity over non-occluded pixels only (KITTI `disp_noc`), if present.
    pub gt_noc: Option<PathBuf>,
    /// Exact occlusion mask (synthetic sets), if present.
    pub occ: Option<PathBuf>,
}

fn sorted_pngs(dir: &Path, suffix: &str) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| GeomError::io(dir, e))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with(suffix))
        })
        .collect();
    out.sort();
    Ok(out)
}

fn existing(p: PathBuf) -> Option<PathBuf> {
    p.exists().then_some(p)
}

/// Pairs every `left_dir/NAME` with `right_dir/NAME`; a missing right image is an error naming it.
fn pair_by_name(
    left_dir: &Path,
    right_dir: &Path,
    suffix: &str,
    gt_dir: Option<&Path>,
    noc_dir: Option<&Path>,
    occ_dir: Option<&Path>,
) -> Result<Vec<StereoPairPaths>> {
    let lefts = sorted_pngs(left_dir, suffix)?;
    if lefts.is_empty() {
        return Err(GeomError::format(
            left_dir,
            format!("no '*{suffix}' images found"),
        ));
    }
    lefts
        .into_iter()
        .map(|left| {
            let name = left.file_name().map(PathBuf::from).unwrap_or_default();
            let right = right_dir.join(&name);
            if !right.exists() {
                return Err(GeomError::format(
                    &right,
                    format!("right image missing for {}", left.display()),
                ));
            }
            Ok(StereoPairPaths {
                gt: gt_dir.and_then(|d| existing(d.join(&name))),
                gt_noc: noc_dir.and_then(|d| existing(d.join(&name))),
                occ: occ_dir.and_then(|d| existing(d.join(&name))),
                left,
                right,
            })
        })
        .collect()
}

/// KITTI 2012 or 2015 training folder (detected by its sub-folders).
pub fn kitti_training(dir: impl AsRef<Path>) -> Result<Vec<StereoPairPaths>> {
    let dir = dir.as_ref();
    let (l, r, occ, noc) = if dir.join("image_2").is_dir() {
        ("image_2", "image_3", "disp_occ_0", "disp_noc_0")
    } else if dir.join("colored_0").is_dir() {
        ("colored_0", "colored_1", "disp_occ", "disp_noc")
    } else {
        return Err(GeomError::format(
            dir,
            "not a KITTI 2012/2015 training folder (no image_2/ or colored_0/)",
        ));
    };
    let gt = dir.join(occ);
    let gt_noc = dir.join(noc);
    pair_by_name(
        &dir.join(l),
        &dir.join(r),
        "_10.png",
        gt.is_dir().then_some(gt.as_path()),
        gt_noc.is_dir().then_some(gt_noc.as_path()),
        None,
    )
}

/// KITTI raw drive folder (`.../2011_09_26_drive_0001_sync`).
pub fn kitti_raw_drive(dir: impl AsRef<Path>) -> Result<Vec<StereoPairPaths>> {
    let dir = dir.as_ref();
    let left = dir.join("image_02").join("data");
    if !left.is_dir() {
        return Err(GeomError::format(
            dir,
            "not a KITTI raw drive folder (no image_02/data/)",
        ));
    }
    pair_by_name(
        &left,
        &dir.join("image_03").join("data"),
        ".png",
        None,
        None,
        None,
    )
}

/// A plain folder with `left/` and `right/` (and optional `disp/`, `occ/`).
pub fn folder_pairs(dir: impl AsRef<Path>) -> Result<Vec<StereoPairPaths>> {
    let dir = dir.as_ref();
    if !dir.join("left").is_dir() || !dir.join("right").is_dir() {
        return Err(GeomError::format(
            dir,
            "not a stereo folder (expected left/ and right/ sub-folders of PNGs)",
        ));
    }
    let gt = dir.join("disp");
    let occ = dir.join("occ");
    pair_by_name(
        &dir.join("left"),
        &dir.join("right"),
        ".png",
        gt.is_dir().then_some(gt.as_path()),
        None,
        occ.is_dir().then_some(occ.as_path()),
    )
}

/// Any of the layouts above, detected from the folder's contents.
pub fn detect(dir: impl AsRef<Path>) -> Result<Vec<StereoPairPaths>> {
    let dir = dir.as_ref();
    if !dir.is_dir() {
        return Err(GeomError::io(
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such folder"),
        ));
    }
    if dir.join("image_2").is_dir() || dir.join("colored_0").is_dir() {
        kitti_training(dir)
    } else if dir.join("image_02").is_dir() {
        kitti_raw_drive(dir)
    } else {
        folder_pairs(dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn touch(p: &Path) {
        fs::create_dir_all(p.parent().unwrap()).unwrap();
        fs::write(p, b"x").unwrap();
    }

    fn root(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gousm-ds-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn kitti_2015_layout_with_gt() {
        let d = root("k15");
        for n in ["000000_10.png", "000001_10.png", "000000_11.png"] {
            touch(&d.join("image_2").join(n));
            touch(&d.join("image_3").join(n));
        }
        touch(&d.join("disp_occ_0/000000_10.png"));
        touch(&d.join("disp_noc_0/000001_10.png"));
        let pairs = detect(&d).unwrap();
        assert_eq!(pairs.len(), 2);
        assert_eq!(pairs[0].gt, Some(d.join("disp_occ_0/000000_10.png")));
        assert_eq!(pairs[0].gt_noc, None);
        assert_eq!(pairs[1].gt, None);
        assert_eq!(pairs[1].gt_noc, Some(d.join("disp_noc_0/000001_10.png")));
    }

    #[test]
    fn raw_drive_and_plain_folder() {
        let d = root("raw");
        touch(&d.join("image_02/data/0000000000.png"));
        touch(&d.join("image_03/data/0000000000.png"));
        assert_eq!(detect(&d).unwrap().len(), 1);
        let p = root("plain");
        touch(&p.join("left/a.png"));
        touch(&p.join("right/a.png"));
        touch(&p.join("disp/a.png"));
        touch(&p.join("occ/a.png"));
        let pairs = detect(&p).unwrap();
        assert_eq!(pairs[0].gt, Some(p.join("disp/a.png")));
        assert_eq!(pairs[0].occ, Some(p.join("occ/a.png")));
    }

    #[test]
    fn errors_name_the_folder_or_file() {
        let p = root("bad");
        touch(&p.join("left/a.png"));
        fs::create_dir_all(p.join("right")).unwrap();
        let e = detect(&p).unwrap_err().to_string();
        assert!(e.contains("right") && e.contains("a.png"), "{e}");
        let e = detect(root("missing")).unwrap_err().to_string();
        assert!(e.contains("missing"), "{e}");
        let empty = root("empty");
        fs::create_dir_all(empty.join("left")).unwrap();
        fs::create_dir_all(empty.join("right")).unwrap();
        assert!(
            detect(&empty)
                .unwrap_err()
                .to_string()
                .contains("no '*.png'")
        );
    }
}
