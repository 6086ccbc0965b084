use super::*;
use nalgebra::Point3;

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A 4 x 2 frame looking along +x from 0.5 m up, centred principal point.
fn request(depth: pb::depth_image::Data) -> pb::ActRequest {
    pb::ActRequest {
        session_id: "s".into(),
        depth: Some(pb::DepthImage {
            width: 4,
            height: 2,
            data: Some(depth),
        }),
        color: None,
        intrinsics: Some(pb::CameraIntrinsics {
            fx: 2.0,
            fy: 2.0,
            cx: 1.5,
            cy: 0.5,
        }),
        camera_pose: Some(pb::Pose {
            z: 0.5,
            qw: 1.0,
            ..Default::default()
        }),
        joint_positions: vec![0.0; DOF],
        gripper: pb::GripperState::Open as i32,
    }
}

fn u16_depth(mm: &[u16]) -> pb::depth_image::Data {
    pb::depth_image::Data::U16Mm(
        mm.iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<_>>()
            .into(),
    )
}

#[test]
fn depth_units_and_holes() {
    let f = decode(&request(u16_depth(&[0, 1500, 1, 65535, 0, 0, 0, 0])), false).unwrap();
    assert_eq!(&f.depth[..4], &[f32::INFINITY, 1.5, 0.001, 65.535]);
    let raw = [
        f32::NAN,
        0.0,
        -1.0,
        f32::INFINITY,
        0.25,
        f32::NEG_INFINITY,
        2.0,
        1e-3,
    ];
    let f = decode(
        &request(pb::depth_image::Data::F32M(f32_bytes(&raw).into())),
        false,
    )
    .unwrap();
    let inf = f32::INFINITY;
    assert_eq!(f.depth, vec![inf, inf, inf, inf, 0.25, inf, 2.0, 1e-3]);
    // Without colour in the policy, every pixel is grey.
    assert_eq!(f.color, vec![[0.5; 3]; 8]);
}

#[test]
fn opencv_principal_point_becomes_the_pixel_centre_convention() {
    let f = decode(&request(u16_depth(&[1000; 8])), false).unwrap();
    // cx = 1.5 (centre of a 4-wide image in OpenCV) is 2.0 here, the image's middle.
    assert_eq!(f.camera.intrinsics.cx, 2.0);
    assert_eq!(f.camera.intrinsics.cy, 1.0);
    // Pixel (1, 0) at 1 m: its centre (1.5, 0.5) is 0.25 m left and 0.25 m up of the axis.
    let p = f.camera.unproject(1.5, 0.5, 1.0);
    assert!((p - Point3::new(-0.25, -0.25, 1.5)).norm() < 1e-6, "{p}");
}

#[test]
fn every_bad_field_is_named() {
    let ok = request(u16_depth(&[1000; 8]));
    let field = |r: &pb::ActRequest, color: bool| decode(r, color).unwrap_err().field;
    let mut r = ok.clone();
    r.depth = None;
    assert_eq!(field(&r, false), "depth");
    let mut r = ok.clone();
    r.depth.as_mut().unwrap().data = Some(u16_depth(&[1000; 7]));
    assert_eq!(field(&r, false), "depth.u16_mm");
    let mut r = ok.clone();
    r.depth.as_mut().unwrap().data = None;
    assert_eq!(field(&r, false), "depth.data");
    let mut r = ok.clone();
    r.depth.as_mut().unwrap().width = 0;
    assert_eq!(field(&r, false), "depth.width");
    let mut r = ok.clone();
    r.depth.as_mut().unwrap().width = 1 << 16;
    r.depth.as_mut().unwrap().height = 1 << 16;
    assert_eq!(field(&r, false), "depth.width");
    assert_eq!(field(&ok, true), "color");
    let mut r = ok.clone();
    r.color = Some(pb::ColorImage {
        width: 4,
        height: 2,
        data: Some(pb::color_image::Data::Rgb8(vec![0; 23].into())),
    });
    assert_eq!(field(&r, true), "color.rgb8");
    r.color.as_mut().unwrap().width = 8;
    assert_eq!(field(&r, true), "color.width");
    let mut r = ok.clone();
    r.intrinsics.as_mut().unwrap().fx = 0.0;
    assert_eq!(field(&r, false), "intrinsics.fx");
    let mut r = ok.clone();
    r.intrinsics.as_mut().unwrap().cy = f64::NAN;
    assert_eq!(field(&r, false), "intrinsics.cy");
    let mut r = ok.clone();
    r.intrinsics = None;
    assert_eq!(field(&r, false), "intrinsics");
    let mut r = ok.clone();
    r.camera_pose.as_mut().unwrap().qw = 0.5;
    let e = decode(&r, false).unwrap_err();
    assert_eq!(e.field, "camera_pose");
    assert!(e.reason.contains("norm is 0.5"), "{e}");
    let mut r = ok.clone();
    r.camera_pose.as_mut().unwrap().x = f64::INFINITY;
    assert_eq!(field(&r, false), "camera_pose");
    let mut r = ok.clone();
    r.joint_positions.pop();
    let e = decode(&r, false).unwrap_err();
    assert_eq!(
        (e.field, e.reason.as_str()),
        ("joint_positions", "6 values; the arm has 7 joints")
    );
    let mut r = ok.clone();
    r.joint_positions[3] = f64::NAN;
    assert_eq!(field(&r, false), "joint_positions");
    let mut r = ok.clone();
    r.gripper = pb::GripperState::Unspecified as i32;
    assert_eq!(field(&r, false), "gripper");
    r.gripper = 77;
    assert_eq!(field(&r, false), "gripper");
}

#[test]
fn colours_decode_and_clamp() {
    let mut r = request(u16_depth(&[1000; 8]));
    let mut rgb = vec![0u8; 24];
    rgb[..3].copy_from_slice(&[255, 0, 51]);
    r.color = Some(pb::ColorImage {
        width: 4,
        height: 2,
        data: Some(pb::color_image::Data::Rgb8(rgb.into())),
    });
    let f = decode(&r, true).unwrap();
    assert_eq!(f.color[0], [1.0, 0.0, 0.2]);
    let mut v = vec![0.25f32; 24];
    v[..3].copy_from_slice(&[2.0, -1.0, f32::NAN]);
    r.color.as_mut().unwrap().data = Some(pb::color_image::Data::RgbF32(f32_bytes(&v).into()));
    let f = decode(&r, true).unwrap();
    assert_eq!(f.color[0], [1.0, 0.0, 0.0]);
    assert_eq!(f.color[1], [0.25; 3]);
}

fn training_camera() -> Camera {
    Camera {
        pose: Isometry3::identity(),
        width: 8,
        height: 8,
        intrinsics: Intrinsics::from_fov(8, 8, 90.0),
    }
}

fn frame_with(width: usize, height: usize, k: Intrinsics, depth: f32) -> SensorFrame {
    SensorFrame {
        camera: Camera {
            pose: Isometry3::translation(0.0, 0.0, 1.0),
            width,
            height,
            intrinsics: k,
        },
        depth: vec![depth; width * height],
        color: vec![[0.1; 3]; width * height],
        joints: [0.0; DOF],
        gripper_closed: false,
    }
}

#[test]
fn the_training_camera_is_recognised_within_a_thousandth_of_a_pixel() {
    let t = training_camera();
    let mut f = frame_with(8, 8, t.intrinsics, 1.0);
    assert!(is_training_camera(&f.camera, &t));
    f.camera.intrinsics.cx += 0.01;
    assert!(!is_training_camera(&f.camera, &t));
    let f = frame_with(16, 16, Intrinsics::from_fov(16, 16, 90.0), 1.0);
    assert!(!is_training_camera(&f.camera, &t));
}

#[test]
fn resampling_into_the_training_camera() {
    let t = training_camera();
    // Twice the resolution over the same field of view: 4 pixels land in each training pixel.
    let mut f = frame_with(16, 16, Intrinsics::from_fov(16, 16, 90.0), 1.0);
    assert_eq!(resample(&mut f, &t), 1.0);
    assert_eq!((f.camera.width, f.camera.height), (8, 8));
    assert_eq!(f.camera.intrinsics, t.intrinsics);
    // The pose is the frame's, not the training camera's.
    assert_eq!(f.camera.pose, Isometry3::translation(0.0, 0.0, 1.0));
    assert!(f.depth.iter().all(|d| *d == 1.0));
    assert!(f.color.iter().all(|c| *c == [0.1; 3]));
    // Half the resolution: one pixel in four gets a depth, the others are holes.
    let mut f = frame_with(4, 4, Intrinsics::from_fov(4, 4, 90.0), 2.0);
    assert_eq!(resample(&mut f, &t), 0.25);
    assert_eq!(f.depth.iter().filter(|d| d.is_finite()).count(), 16);
    // A narrower field of view (45 degrees) fills the middle only: its rays land within
    // 4 ± 4 tan(22.5°) = [2.34, 5.66] px, training columns and rows 2 to 5.
    let mut f = frame_with(64, 64, Intrinsics::from_fov(64, 64, 45.0), 1.0);
    assert_eq!(resample(&mut f, &t), 16.0 / 64.0);
    // Nearest wins: a near pixel among far ones keeps its depth and colour.
    let mut f = frame_with(16, 16, Intrinsics::from_fov(16, 16, 90.0), 3.0);
    f.depth[0] = 0.5;
    f.color[0] = [0.9; 3];
    resample(&mut f, &t);
    assert_eq!((f.depth[0], f.color[0]), (0.5, [0.9; 3]));
    assert_eq!(f.depth[1], 3.0);
}
