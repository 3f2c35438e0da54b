//! The camera-settings parser on arbitrary text: an error or valid intrinsics, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let path = std::path::Path::new("_camera_settings.json");
        if let Ok(c) = edmpose_dataset::parse_camera_settings(path, text) {
            assert!(c.fx.is_finite() && c.fx > 0.0 && c.fy.is_finite() && c.fy > 0.0);
            assert!(c.width > 0 && c.height > 0);
        }
    }
});
