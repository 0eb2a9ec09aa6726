//! Training data: datasets whose loaders check the layout and say what is missing, the
//! synthetic generator, random crops and photometric augmentation.
//!
//! Every random choice is a pure function of `(seed, step, slot)`, so a resumed run sees
//! exactly the samples an uninterrupted one would.

pub mod synthetic;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::guidance::SparseHints;
use crate::io::disparity::Disparity;
use crate::io::image::{read_pair, RgbImage};
use crate::rng::{unit, SplitMix64};

pub use synthetic::{
    generate, generate_sequence, SequenceMotion, SyntheticConfig, SyntheticFrame, SyntheticPair,
};

/// One training or validation sample.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Left image.
    pub left: RgbImage,
    /// Right image.
    pub right: RgbImage,
    /// Left-view ground truth (NaN = invalid), if the dataset has it.
    pub gt: Option<Disparity>,
    /// Sparse hints from a sensor (e.g. KITTI `velodyne`-style PNGs), if present.
    pub hints: Option<SparseHints>,
    /// Where it comes from (for messages).
    pub name: String,
}

/// A dataset description in a training config.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DatasetConfig {
    /// Generated scenes; `count` distinct scenes (seeds `seed .. seed + count`).
    Synthetic {
        /// Generator settings.
        #[serde(flatten)]
        config: SyntheticConfig,
        /// Number of distinct scenes.
        count: usize,
        /// First scene seed.
        #[serde(default)]
        seed: u64,
    },
    /// Explicit pairs: `left`, `right`, optional `gt` (KITTI PNG or PFM), optional `hints`.
    Pairs {
        /// The pairs.
        pairs: Vec<PairPaths>,
    },
    /// A text file with one pair per line: `left right [gt [hints]]` (relative to the file).
    FileList {
        /// The list file.
        path: PathBuf,
    },
    /// Middlebury layout: scene folders holding `im0.png`, `im1.png`, `disp0.pfm`.
    Middlebury {
        /// The root folder.
        root: PathBuf,
    },
    /// KITTI 2015 `training/` layout (`image_2`, `image_3`, `disp_occ_0`, `*_10.png`).
    Kitti2015 {
        /// The folder that holds `training/`.
        root: PathBuf,
    },
    /// KITTI 2012 `training/` layout (`colored_0`, `colored_1`, `disp_occ`).
    Kitti2012 {
        /// The folder that holds `training/`.
        root: PathBuf,
    },
    /// SceneFlow-style folders: `left/`, `right/`, `disparity/` (PFM) with matching names.
    SceneFlow {
        /// The root folder.
        root: PathBuf,
    },
    /// Several datasets in one (samples drawn uniformly over all of them).
    Concat {
        /// The parts.
        parts: Vec<DatasetConfig>,
    },
}

/// Paths of one pair.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PairPaths {
    /// Left image.
    pub left: PathBuf,
    /// Right image.
    pub right: PathBuf,
    /// Ground truth (KITTI 16-bit PNG or PFM).
    #[serde(default)]
    pub gt: Option<PathBuf>,
    /// Sparse hints (KITTI 16-bit PNG or PFM).
    #[serde(default)]
    pub hints: Option<PathBuf>,
}

/// A dataset: a list of samples, generated or read on demand.
#[derive(Debug, Clone)]
pub enum Dataset {
    /// Generated scenes.
    Synthetic {
        /// Generator settings.
        config: SyntheticConfig,
        /// Seeds of the scenes.
        seeds: Vec<u64>,
    },
    /// Files on disk.
    Files(Vec<PairPaths>),
    /// Several datasets, indexed one after the other.
    Concat(Vec<Dataset>),
}

fn missing(path: &Path, what: &str) -> Error {
    Error::bad_file(path, format!("dataset layout: {what} not found"))
}

fn list_png(dir: &Path, suffix: &str) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(missing(dir, "folder"));
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(suffix))
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(missing(dir, &format!("files ending in '{suffix}'")));
    }
    Ok(v)
}

fn kitti(root: &Path, left: &str, right: &str, gt: &str) -> Result<Vec<PairPaths>> {
    let t = root.join("training");
    let lefts = list_png(&t.join(left), "_10.png")?;
    let mut out = Vec::new();
    for l in lefts {
        let name = l.file_name().expect("file").to_owned();
        let r = t.join(right).join(&name);
        let g = t.join(gt).join(&name);
        for p in [&r, &g] {
            if !p.is_file() {
                return Err(missing(p, "file"));
            }
        }
        let v = t.join("velodyne").join(&name);
        out.push(PairPaths {
            left: l,
            right: r,
            gt: Some(g),
            hints: v.is_file().then_some(v),
        });
    }
    Ok(out)
}

impl DatasetConfig {
    /// Opens the dataset, checking that every file it lists exists.
    pub fn open(&self) -> Result<Dataset> {
        let files = match self {
            Self::Concat { parts } => {
                if parts.is_empty() {
                    return Err(Error::invalid("data.parts", "a concat dataset needs parts"));
                }
                return Ok(Dataset::Concat(
                    parts.iter().map(|p| p.open()).collect::<Result<_>>()?,
                ));
            }
            Self::Synthetic {
                config,
                count,
                seed,
            } => {
                if *count == 0 {
                    return Err(Error::invalid("data.count", "must be > 0"));
                }
                for (key, v) in [
                    ("data.weak_texture", config.weak_texture),
                    ("data.thin", config.thin),
                ] {
                    if !(0.0..=1.0).contains(&v) {
                        return Err(Error::invalid(
                            key,
                            format!("{v} is not a probability in [0, 1]"),
                        ));
                    }
                }
                return Ok(Dataset::Synthetic {
                    config: *config,
                    seeds: (0..*count as u64).map(|i| seed + i).collect(),
                });
            }
            Self::Pairs { pairs } => pairs.clone(),
            Self::FileList { path } => {
                let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
                let base = path.parent().unwrap_or(Path::new("."));
                let mut v = Vec::new();
                for (n, line) in text.lines().enumerate() {
                    let f: Vec<&str> = line.split_whitespace().collect();
                    if f.is_empty() || f[0].starts_with('#') {
                        continue;
                    }
                    if f.len() < 2 || f.len() > 4 {
                        return Err(Error::bad_file(
                            path,
                            format!("line {}: expected 'left right [gt [hints]]'", n + 1),
                        ));
                    }
                    v.push(PairPaths {
                        left: base.join(f[0]),
                        right: base.join(f[1]),
                        gt: f.get(2).map(|p| base.join(p)),
                        hints: f.get(3).map(|p| base.join(p)),
                    });
                }
                v
            }
            Self::Middlebury { root } => {
                if !root.is_dir() {
                    return Err(missing(root, "folder"));
                }
                let mut scenes: Vec<PathBuf> = std::fs::read_dir(root)
                    .map_err(|e| Error::io(root, e))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.is_dir())
                    .collect();
                scenes.sort();
                scenes
                    .into_iter()
                    .map(|s| PairPaths {
                        left: s.join("im0.png"),
                        right: s.join("im1.png"),
                        gt: Some(s.join("disp0.pfm")),
                        hints: None,
                    })
                    .collect()
            }
            Self::Kitti2015 { root } => kitti(root, "image_2", "image_3", "disp_occ_0")?,
            Self::Kitti2012 { root } => kitti(root, "colored_0", "colored_1", "disp_occ")?,
            Self::SceneFlow { root } => {
                let lefts = list_png(&root.join("left"), ".png")?;
                lefts
                    .into_iter()
                    .map(|l| {
                        let name = l.file_name().expect("file").to_owned();
                        let stem = l.file_stem().expect("stem").to_string_lossy().into_owned();
                        PairPaths {
                            left: l,
                            right: root.join("right").join(name),
                            gt: Some(root.join("disparity").join(format!("{stem}.pfm"))),
                            hints: None,
                        }
                    })
                    .collect()
            }
        };
        if files.is_empty() {
            return Err(Error::invalid("data", "the dataset has no pairs"));
        }
        for p in &files {
            for f in [
                Some(&p.left),
                Some(&p.right),
                p.gt.as_ref(),
                p.hints.as_ref(),
            ]
            .into_iter()
            .flatten()
            {
                if !f.is_file() {
                    return Err(missing(f, "file"));
                }
            }
        }
        Ok(Dataset::Files(files))
    }
}

impl Dataset {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            Self::Synthetic { seeds, .. } => seeds.len(),
            Self::Files(f) => f.len(),
            Self::Concat(parts) => parts.iter().map(|p| p.len()).sum(),
        }
    }

    /// Whether the dataset is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Loads sample `i`.
    pub fn get(&self, i: usize) -> Result<Sample> {
        match self {
            Self::Concat(parts) => {
                let mut i = i;
                for p in parts {
                    if i < p.len() {
                        return p.get(i);
                    }
                    i -= p.len();
                }
                Err(Error::invalid("dataset index", format!("{i} out of range")))
            }
            Self::Synthetic { config, seeds } => {
                let p = generate(config, seeds[i]);
                Ok(Sample {
                    left: p.left,
                    right: p.right,
                    gt: Some(p.disparity),
                    hints: None,
                    name: format!("synthetic#{}", seeds[i]),
                })
            }
            Self::Files(files) => {
                let f = &files[i];
                let (left, right) = read_pair(&f.left, &f.right)?;
                let gt = f.gt.as_deref().map(Disparity::read).transpose()?;
                if let (Some(g), Some(p)) = (&gt, &f.gt) {
                    if (g.width, g.height) != (left.width, left.height) {
                        return Err(Error::bad_file(
                            p,
                            "ground truth size differs from the images",
                        ));
                    }
                }
                // Read without a range limit here (the dataset does not know the network's
                // max_disp); the trainer checks the range and names this file.
                let hints = f
                    .hints
                    .as_deref()
                    .map(|p| SparseHints::read(p, usize::MAX))
                    .transpose()?;
                if let (Some(h), Some(p)) = (&hints, &f.hints) {
                    if (h.width, h.height) != (left.width, left.height) {
                        return Err(Error::bad_file(
                            p,
                            format!(
                                "hint map is {}x{} but the images are {}x{}",
                                h.width, h.height, left.width, left.height
                            ),
                        ));
                    }
                }
                Ok(Sample {
                    left,
                    right,
                    gt,
                    hints,
                    name: f.hints.as_ref().map_or(f.left.display().to_string(), |h| {
                        format!("{} (hints {})", f.left.display(), h.display())
                    }),
                })
            }
        }
    }

    /// A deterministic split: every `k`-th sample (k = round(1 / fraction)) goes to
    /// validation, the rest to training (sorted order, as the official 80/20 protocol).
    pub fn split(&self, val_fraction: f64) -> (Vec<usize>, Vec<usize>) {
        let n = self.len();
        if val_fraction <= 0.0 || n < 2 {
            return ((0..n).collect(), Vec::new());
        }
        let k = (1.0 / val_fraction).round().max(2.0) as usize;
        let (val, train): (Vec<usize>, Vec<usize>) = (0..n).partition(|i| i % k == k - 1);
        (train, val)
    }
}

/// Randomness for one sample of one step: a pure function of `(seed, step, slot)`.
pub(crate) fn sample_rng(seed: u64, step: u64, slot: u64) -> SplitMix64 {
    let mut s = SplitMix64(
        seed ^ step.wrapping_mul(0xA24B_AED4_963E_E407) ^ slot.wrapping_mul(0x9FB2_1C65_1E98_DF25),
    );
    s.next_u64();
    s
}

/// Crops the same random `h x w` window from both images, the ground truth and the hints.
pub(crate) fn random_crop(s: &Sample, h: usize, w: usize, rng: &mut SplitMix64) -> Result<Sample> {
    if s.left.height < h || s.left.width < w {
        return Err(Error::invalid(
            "data.crop",
            format!(
                "{}x{} crop does not fit {} ({}x{})",
                w, h, s.name, s.left.width, s.left.height
            ),
        ));
    }
    let x = (unit(rng) * (s.left.width - w + 1) as f64) as usize;
    let y = (unit(rng) * (s.left.height - h + 1) as f64) as usize;
    let hints = s
        .hints
        .as_ref()
        .map(|hm| {
            if (hm.width, hm.height) != (s.left.width, s.left.height) {
                return Err(Error::invalid(
                    "hints",
                    format!(
                        "{}: hint map is {}x{} but the images are {}x{}",
                        s.name, hm.width, hm.height, s.left.width, s.left.height
                    ),
                ));
            }
            let d = Disparity {
                width: hm.width,
                height: hm.height,
                data: hm.data.clone(),
            };
            Ok(SparseHints {
                width: w,
                height: h,
                data: d.crop(x, y, w, h)?.data,
            })
        })
        .transpose()?;
    Ok(Sample {
        left: s.left.crop(x, y, w, h)?,
        right: s.right.crop(x, y, w, h)?,
        gt: s.gt.as_ref().map(|g| g.crop(x, y, w, h)).transpose()?,
        hints,
        name: s.name.clone(),
    })
}

/// Photometric augmentation applied identically to both views: brightness, contrast and
/// per-channel gain, each within `strength` (0 = none); values stay in [0, 1].
pub fn photometric(s: &mut Sample, strength: f64, rng: &mut SplitMix64) {
    if strength <= 0.0 {
        return;
    }
    let mut r = || ((unit(rng) * 2.0 - 1.0) * strength) as f32;
    let (bright, contrast) = (r(), 1.0 + r());
    let gain = [1.0 + r(), 1.0 + r(), 1.0 + r()];
    for img in [&mut s.left, &mut s.right] {
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = (((*v - 0.5) * contrast + 0.5 + bright) * gain[i % 3]).clamp(0.0, 1.0);
        }
    }
}
