//! The URDF path (XML → model → kinematics) on arbitrary text: an error naming the element,
//! or a model whose forward kinematics runs, never a panic.
#![no_main]

use edmpose_robot::{forward_kinematics, ChainSpec, KinematicsData, RobotModel};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let dir = std::path::Path::new("/nonexistent");
    if let Ok(model) = RobotModel::from_urdf_str(
        std::path::Path::new("fuzz.urdf"),
        text,
        dir,
        &ChainSpec::default(),
    ) {
        let q: Vec<f64> = model.joints().iter().map(|j| j.limits.midpoint()).collect();
        let mut data = KinematicsData::new(&model);
        forward_kinematics(&model, &mut data, &q).expect("midpoints are valid joints");
        for l in 0..model.links().len() {
            assert!(data.link_origin(l).coords.iter().all(|v| v.is_finite()));
        }
    }
});
