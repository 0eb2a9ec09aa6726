//! burn-wgpu against burn-flex: the same network, weights and inputs on both backends give the
//! same disparities (feature `wgpu`; on a GPU, or without one on Mesa's lavapipe software
//! Vulkan driver: `apt-get install mesa-vulkan-drivers`, README "Backends").

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::{GuidanceConfig, GuidanceMode, SparseHints};
use guided_stereo::{read_pair, Disparity, StereoModel};

use crate::common::{data, diff};

#[test]
fn wgpu_disparities_equal_flex() {
    let (l, r) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    // A 256x256 crop (the smallest input the network takes) with structure (the motorcycle),
    // small enough for a software driver.
    let (l, r) = (
        l.crop(250, 150, 256, 256).unwrap(),
        r.crop(250, 150, 256, 256).unwrap(),
    );
    let gt = Disparity::read(&data("motorcycle/disp_gt.png")).unwrap();
    let mut hints = SparseHints::empty(256, 256);
    for y in (0..256).step_by(7) {
        for x in (0..256).step_by(5) {
            let d = gt.data[(150 + y) * gt.width + 250 + x];
            if d > 0.0 && d < 192.0 {
                hints.data[y * 256 + x] = d;
            }
        }
    }
    let cpu = StereoModel::kitti2015(&Device::flex()).unwrap();
    let gpu = StereoModel::kitti2015(&Device::wgpu(DeviceKind::DefaultDevice)).unwrap();
    let a = cpu.predict(&l, &r).unwrap();
    let b = gpu.predict(&l, &r).unwrap();
    let (max, mean, range) = diff(&b.data, &a.data);
    println!("unguided: max |d| {max:.3e} px, mean {mean:.3e} px (disparities up to {range:.1})");
    assert!(
        max <= 2e-2 && mean <= 1e-3,
        "unguided: max {max}, mean {mean}"
    );
    let config = GuidanceConfig::new().with_mode(GuidanceMode::Fs);
    let (ga, gb) = (
        cpu.guidance(config.clone()).unwrap(),
        gpu.guidance(config).unwrap(),
    );
    let a = cpu.predict_guided(&l, &r, &hints, &ga).unwrap();
    let b = gpu.predict_guided(&l, &r, &hints, &gb).unwrap();
    let (max, mean, _) = diff(&b.data, &a.data);
    println!("guided f^s: max |d| {max:.3e} px, mean {mean:.3e} px");
    assert!(
        max <= 2e-2 && mean <= 1e-3,
        "guided: max {max}, mean {mean}"
    );
}
