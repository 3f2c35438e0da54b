//! Parser tests: every malformed input is an error naming the file and the field.

use std::path::Path;

use edmpose_dataset::{parse_camera_settings, parse_frame, DatasetError};

const GOOD: &str = r#"{"objects":[{"keypoints":[
  {"name":"a","location":[0,0,100],"projected_location":[1,2]},
  {"name":"b","location":[0,0,300],"projected_location":null}],
  "camera_from_base":[[1,0,0,0],[0,1,0,0],[0,0,1,2],[0,0,0,1]]}],
  "sim_state":{"joints":[{"name":"panda/j1","position":0.5}]}}"#;

#[test]
fn good_frame_parses_with_units_and_nulls() {
    let f = parse_frame(Path::new("f.json"), GOOD).unwrap();
    assert_eq!(f.keypoints.len(), 2);
    // Median distance 200 > 20: centimetres, converted to metres.
    assert_eq!(f.keypoints[0].location_m, Some([0.0, 0.0, 1.0]));
    assert_eq!(f.keypoints[1].pixel, None);
    assert_eq!(f.joint("j1"), Some(0.5));
    assert_eq!(f.camera_from_base.unwrap()[(2, 3)], 2.0);
}

fn err(text: &str) -> String {
    parse_frame(Path::new("dir/000001.json"), text)
        .unwrap_err()
        .to_string()
}

#[test]
fn malformed_and_missing_fields_are_named() {
    assert!(err("{\"objects\": [").contains("dir/000001.json: malformed JSON"));
    assert!(err("{}").contains("missing field `objects`"));
    assert!(err(r#"{"objects":[{}]}"#).contains("`objects[0].keypoints`"));
    assert!(err(r#"{"objects":[{"keypoints":[]}]}"#).contains("`sim_state`"));
    let dup = GOOD.replace("\"name\":\"b\"", "\"name\":\"a\"");
    assert!(err(&dup).contains("duplicate keypoint `a`"));
    let bad_num = GOOD.replace("[1,2]", "[1,\"x\"]");
    assert!(err(&bad_num).contains("objects[0].keypoints[0].projected_location"));
    let short = GOOD.replace("[1,2]", "[1]");
    assert!(err(&short).contains("expected 2 numbers, got 1"));
    let bad_pose = GOOD.replace("[0,0,0,1]]", "[0,0,1,1]]");
    assert!(err(&bad_pose).contains("last row"));
    let no_pos = GOOD.replace(",\"position\":0.5", "");
    assert!(err(&no_pos).contains("sim_state.joints[0].position"));
}

#[test]
fn camera_settings_errors_are_named() {
    let p = Path::new("_camera_settings.json");
    let good = r#"{"camera_settings":[{"intrinsic_settings":{"fx":600,"fy":600,"cx":320,"cy":240},
        "captured_image_size":{"width":640,"height":480}}]}"#;
    let c = parse_camera_settings(p, good).unwrap();
    assert_eq!((c.width, c.height), (640, 480));
    let e = parse_camera_settings(p, &good.replace("\"fx\":600,", "")).unwrap_err();
    assert!(matches!(e, DatasetError::Missing { ref field, .. } if field.ends_with(".fx")));
    let e = parse_camera_settings(p, &good.replace("\"fx\":600", "\"fx\":-1")).unwrap_err();
    assert!(e.to_string().contains("focal lengths must be positive"));
    let e = parse_camera_settings(p, &good.replace("640", "0")).unwrap_err();
    assert!(e.to_string().contains("captured_image_size.width"));
}
