//! Files in and out: images, disparity and depth maps, atomic writes, plots. Nothing here
//! knows the network or the guidance; they build on it.
//!
//! - [`image`]: RGB images (8- and 16-bit PNG), stereo pairs, the padding to the network's
//!   multiple of 16;
//! - [`disparity`]: the disparity map type and its formats (KITTI 16-bit PNG, PFM, colour
//!   map), depth conversion;
//! - [`confidence`]: per-pixel confidence maps and their files (PFM, 16-bit PNG);
//! - [`calib`]: stereo calibration files (Middlebury, KITTI, OpenCV / ROS YAML, JSON);
//! - [`rig`]: calibrations of unrectified rigs (OpenCV `stereoCalibrate`, Kalibr, ROS
//!   `camera_info`): intrinsics, distortion, pose;
//! - [`pointcloud`]: coloured point clouds as PLY;
//! - [`colormap`]: Turbo, KITTI and grey pictures on a robust range;
//! - [`legend`]: the colour bar under a picture, in pixels or metres;
//! - `atomic`: temporary file + rename for every write;
//! - [`crash`]: named crash points for the durability tests (inert unless a test sets them);
//! - [`plot`]: line plots of training curves and density sweeps (feature `plot`).

pub(crate) mod atomic;
pub mod calib;
pub mod colormap;
pub mod confidence;
pub mod crash;
pub mod disparity;
pub mod image;
pub mod legend;
#[cfg(feature = "plot")]
pub mod plot;
pub mod pointcloud;
pub mod rig;
