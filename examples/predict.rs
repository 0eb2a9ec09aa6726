//! Predict the disparity of a stereo pair with the bundled official weights.
//!
//! `cargo run --release --example predict -- left.png right.png out.png`

use guided_stereo::{burn::prelude::Device, read_pair, StereoModel};

fn main() -> guided_stereo::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [l, r, out] = args.as_slice() else {
        eprintln!("usage: predict LEFT RIGHT OUT.png");
        std::process::exit(2);
    };
    // Subnormal floats flushed on rayon's workers (full speed on peaked distributions).
    guided_stereo::device::configure_cpu_threads();
    let model = StereoModel::kitti2015(&Device::flex())?;
    let (left, right) = read_pair(l.as_ref(), r.as_ref())?;
    let disp = model.predict(&left, &right)?;
    // Turbo on the robust default range, with a colour bar in pixels of disparity.
    disp.write_color(
        out.as_ref(),
        guided_stereo::io::colormap::Colormap::Turbo,
        None,
        Some(guided_stereo::io::legend::LegendScale::Disparity),
    )?;
    println!("{}x{} disparity written to {out}", disp.width, disp.height);
    Ok(())
}
