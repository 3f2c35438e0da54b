//! The DREAM frame parser on arbitrary text: an error or a frame, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(frame) = edmpose_dataset::parse_frame(std::path::Path::new("fuzz.json"), text) {
            // What the pipeline reads next must not panic either.
            for k in &frame.keypoints {
                let _ = frame.keypoint(&k.name);
            }
            let _ = frame.joint("panda_joint1");
        }
    }
});
