//! Camera and trace properties: known values, round trips, resampling, metrics.

use llarva_trace::metrics::{self, TraceMetrics};
use llarva_trace::{episode_traces, Camera, IntPixel, Intrinsics, Pixel, Trace, TraceError};
use ndarray::{array, Array2};
use proptest::prelude::*;

fn front_camera() -> Camera {
    Camera::look_at(
        [1.3, 0.0, 1.6],
        [0.3, 0.0, 0.8],
        [0.0, 0.0, 1.0],
        45.0,
        128,
        128,
    )
    .expect("the documented camera is valid")
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

// Worked by hand: eye (1.3, 0, 1.6), target (0.3, 0, 0.8), so z = (-1, 0, -0.8)/n with
// n = sqrt(1.64), x = (0, 1, 0), y = (0.8, 0, -1)/n, fy = 64 / tan(22.5°) = 154.50966799...
#[test]
fn hand_computed_front_camera() {
    let cam = front_camera();
    let n = 1.64f64.sqrt();
    let k = cam.intrinsics();
    assert!(close(k.fy, 154.509_667_991_878, 1e-9));
    assert_eq!(k.fx, k.fy);
    assert_eq!((k.cx, k.cy), (64.0, 64.0));
    let r = cam.rotation();
    assert!(close(r[0][0], 0.0, 1e-15) && close(r[0][1], 1.0, 1e-15));
    assert!(close(r[1][0], 0.8 / n, 1e-15) && close(r[1][2], -1.0 / n, 1e-15));
    assert!(close(r[2][0], -1.0 / n, 1e-15) && close(r[2][2], -0.8 / n, 1e-15));

    // 10 cm towards world +y: right of centre. d = (-1, 0.1, -0.8): dx = 0.1, dy = 0, dz = n.
    let p = cam.project([0.3, 0.1, 0.8]).unwrap();
    assert!(close(p.x, 76.065_178_049_225_6, 1e-9), "{p:?}");
    assert!(close(p.y, 64.0, 1e-9), "{p:?}");
    // 10 cm up: above centre. d = (-1, 0, -0.7): dy = -0.1/n, dz = 1.56/n.
    let p = cam.project([0.3, 0.0, 0.9]).unwrap();
    assert!(close(p.x, 64.0, 1e-9), "{p:?}");
    assert!(close(p.y, 54.095_534_103_084_7, 1e-9), "{p:?}");
}

#[test]
fn hand_computed_identity_camera() {
    let k = Intrinsics {
        fx: 100.0,
        fy: 50.0,
        cx: 40.0,
        cy: 30.0,
        width: 80,
        height: 60,
    };
    let id = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let cam = Camera::from_extrinsic(k, id).unwrap();
    // u = 100 * 1/4 + 40, v = 50 * -2/4 + 30.
    assert_eq!(cam.project([1.0, -2.0, 4.0]), Some(Pixel::new(65.0, 5.0)));
    // A camera moved 1 m along world +x sees the same point 1 m further left.
    let mut moved = id;
    moved[0][3] = -1.0;
    let cam = Camera::from_extrinsic(k, moved).unwrap();
    assert_eq!(cam.eye(), [1.0, 0.0, 0.0]);
    assert_eq!(cam.project([1.0, -2.0, 4.0]), Some(Pixel::new(40.0, 5.0)));
}

#[test]
fn behind_and_on_the_camera_plane_are_rejected() {
    let cam = front_camera();
    let eye = cam.eye();
    let forward = cam.rotation()[2];
    for s in [1e-12, 0.0, -0.5, -10.0] {
        let p = [0, 1, 2].map(|i| eye[i] + s * forward[i]);
        assert_eq!(cam.project(p), None, "s = {s}");
    }
    assert_eq!(cam.project([f64::NAN, 0.0, 0.0]), None);
    assert_eq!(cam.project([f64::INFINITY, 0.0, 0.0]), None);
    let uv = cam
        .project_many(array![[eye[0] - forward[0], eye[1], eye[2] - forward[2]]].view())
        .unwrap();
    assert!(uv.iter().all(|v| v.is_nan()));
}

#[test]
fn bad_cameras_are_errors_naming_the_value() {
    let err = Camera::look_at([1.0; 3], [1.0; 3], [0.0, 0.0, 1.0], 45.0, 8, 8).unwrap_err();
    assert!(err.to_string().contains("[1.0, 1.0, 1.0]"), "{err}");
    let err = Camera::look_at([0.0; 3], [1.0, 0.0, 0.0], [0.0; 3], 45.0, 8, 8).unwrap_err();
    assert!(matches!(err, TraceError::DegenerateUp { .. }), "{err}");
    let err = Camera::look_at([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.0, 8, 8).unwrap_err();
    assert_eq!(
        err.to_string(),
        "vertical field of view must be in (0, 180) degrees, got 0"
    );
    let err = Camera::look_at([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 45.0, 0, 8).unwrap_err();
    assert!(err.to_string().contains("0x8"), "{err}");
    let err = Camera::look_at(
        [f64::NAN, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        45.0,
        8,
        8,
    )
    .unwrap_err();
    assert!(err.to_string().contains("NaN"), "{err}");

    let k = front_camera().intrinsics();
    // A reflection is orthonormal but not a rotation.
    let mirror = [
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let err = Camera::from_extrinsic(k, mirror).unwrap_err();
    assert!(err.to_string().contains("det = -1"), "{err}");
}

#[test]
fn camera_serde_round_trip_and_validation() {
    let cam = front_camera();
    let json = serde_json::to_string_pretty(&cam).unwrap();
    assert!(json.contains("\"rotation\"") && json.contains("\"fx\""));
    let back: Camera = serde_json::from_str(&json).unwrap();
    assert_eq!(back, cam);

    let mut value: serde_json::Value = serde_json::from_str(&json).unwrap();
    value["rotation"][0][0] = serde_json::json!(3.0);
    let err = serde_json::from_value::<Camera>(value).unwrap_err();
    assert!(err.to_string().contains("not a proper rotation"), "{err}");
}

#[test]
fn extrinsic_4x4_round_trip() {
    let cam = front_camera();
    let e = cam.extrinsic();
    let m = [e[0], e[1], e[2], [0.0, 0.0, 0.0, 1.0]];
    assert_eq!(
        Camera::from_extrinsic_4x4(cam.intrinsics(), m).unwrap(),
        cam
    );
}

#[test]
fn in_frame_uses_half_open_pixels() {
    let cam = front_camera();
    assert!(cam.in_frame(Pixel::new(0.0, 0.0)));
    assert!(cam.in_frame(Pixel::new(127.999, 127.999)));
    assert!(!cam.in_frame(Pixel::new(128.0, 0.0)));
    assert!(!cam.in_frame(Pixel::new(0.0, 128.0)));
    assert_eq!(Pixel::new(127.999, 0.0).to_int(), IntPixel::new(127, 0));
}

#[test]
fn positions_outside_the_image_are_skipped() {
    let cam = front_camera();
    // Frame 1 is far to the side, frame 2 behind the camera.
    let t = Trace::from_positions(
        &cam,
        &[
            [0.3, 0.0, 0.8],
            [0.3, 5.0, 0.8],
            [2.0, 0.0, 2.0],
            [0.3, 0.1, 0.8],
        ],
    )
    .unwrap();
    let frames: Vec<usize> = t.points().iter().map(|p| p.frame).collect();
    assert_eq!(frames, [0, 3]);
    assert!(t.pixels().all(|p| cam.in_frame(p)));
    let arr = Trace::from_positions_array(
        &cam,
        array![
            [0.3, 0.0, 0.8],
            [0.3, 5.0, 0.8],
            [2.0, 0.0, 2.0],
            [0.3, 0.1, 0.8]
        ]
        .view(),
    )
    .unwrap();
    assert_eq!(arr, t);
    let err = Trace::from_positions_array(&cam, array![[0.3, 0.0]].view()).unwrap_err();
    assert_eq!(
        err.to_string(),
        "expected an N x 3 array of positions array, got shape [1, 2]"
    );
}

#[test]
fn release_subsampling_matches_the_release() {
    let line = |n: usize| Trace::from_pixels((0..n).map(|i| Pixel::new(i as f64, 0.0))).unwrap();
    // stride = max(1, floor(len / 30)), every stride-th point from the first.
    for (len, stride, count) in [
        (150, 5, 30),
        (59, 1, 59),
        (60, 2, 30),
        (89, 2, 45),
        (10, 1, 10),
    ] {
        let s = line(len).subsample_release(30).unwrap();
        assert_eq!(s.len(), count, "len {len}");
        let frames: Vec<usize> = s.points().iter().map(|p| p.frame).collect();
        let want: Vec<usize> = (0..len).step_by(stride).collect();
        assert_eq!(frames, want, "len {len}");
    }
    assert!(line(0).subsample_release(30).unwrap().is_empty());
}

#[test]
fn from_gives_the_suffix() {
    let t = Trace::new(
        [0, 2, 5, 9]
            .into_iter()
            .map(|frame| llarva_trace::TracePoint {
                frame,
                pixel: Pixel::new(frame as f64, 1.0),
            })
            .collect(),
    )
    .unwrap();
    // Frame 3 was skipped (not visible): P_{3:N} starts at the next visible frame.
    let frames: Vec<usize> = t.from(3).points().iter().map(|p| p.frame).collect();
    assert_eq!(frames, [5, 9]);
    assert_eq!(t.from(0), t);
    assert!(t.from(10).is_empty());
}

#[test]
fn episode_traces_are_release_suffixes() {
    let cam = front_camera();
    let positions = Array2::from_shape_fn((150, 3), |(i, c)| {
        [0.35, -0.2 + 0.0025 * i as f64, 0.95 - 0.001 * i as f64][c]
    });
    let all = episode_traces(&cam, positions.view(), 30).unwrap();
    let full = Trace::from_positions_array(&cam, positions.view()).unwrap();
    assert_eq!(all.len(), 150);
    for (t, trace) in all.iter().enumerate() {
        assert_eq!(trace, &full.from(t).subsample_release(30).unwrap());
        assert_eq!(trace.first().unwrap().frame, t);
        assert!((30..60).contains(&trace.len()) || trace.len() == 150 - t);
    }
}

#[test]
fn empty_traces_are_errors_not_nan() {
    let empty = Trace::default();
    let one = Trace::from_pixels([Pixel::new(1.0, 1.0)]).unwrap();
    for (a, b, which) in [(&empty, &one, "predicted"), (&one, &empty, "ground-truth")] {
        for result in [
            metrics::ade(a, b),
            metrics::fde(a, b),
            metrics::frechet(a, b),
            metrics::dtw(a, b),
        ] {
            let err = result.unwrap_err();
            assert_eq!(
                err.to_string(),
                format!("the {which} trace is empty (0 points)")
            );
        }
    }
    assert!(TraceMetrics::compute(&empty, &empty).is_err());
}

#[test]
fn single_point_traces() {
    let a = Trace::from_pixels([Pixel::new(0.0, 0.0)]).unwrap();
    let b = Trace::from_pixels([Pixel::new(3.0, 4.0), Pixel::new(6.0, 8.0)]).unwrap();
    assert_eq!(metrics::frechet(&a, &b).unwrap(), 10.0);
    assert_eq!(metrics::dtw(&a, &b).unwrap(), 15.0);
    assert_eq!(metrics::fde(&a, &b).unwrap(), 10.0);
    // The two-point prediction resampled to one point is its first point.
    assert_eq!(metrics::ade(&b, &a).unwrap(), 5.0);
    let r = a.resample_arc_length(4).unwrap();
    assert_eq!(r.len(), 4);
    assert!(r.pixels().all(|p| p == Pixel::new(0.0, 0.0)));
}

#[test]
fn trace_serde_checks_frames() {
    let t = Trace::from_int_pixels(&[IntPixel::new(1, 2), IntPixel::new(3, 4)]);
    let json = serde_json::to_string(&t).unwrap();
    assert!(json.starts_with('['), "{json}");
    assert_eq!(serde_json::from_str::<Trace>(&json).unwrap(), t);
    let bad = r#"[{"frame":3,"pixel":{"x":1.0,"y":2.0}},{"frame":1,"pixel":{"x":1.0,"y":2.0}}]"#;
    let err = serde_json::from_str::<Trace>(bad).unwrap_err();
    assert!(err.to_string().contains("frame 1 after frame 3"), "{err}");
}

fn arb_camera() -> impl Strategy<Value = Camera> {
    (
        prop::array::uniform3(-3.0..3.0f64),
        prop::array::uniform3(-1.0..1.0f64),
        prop::array::uniform3(-1.0..1.0f64),
        10.0..120.0f64,
        16u32..640,
        16u32..480,
    )
        .prop_filter_map("degenerate look-at", |(eye, dir, up, fovy, w, h)| {
            let target = [eye[0] + dir[0], eye[1] + dir[1], eye[2] + dir[2]];
            let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
            let u = (up[0] * up[0] + up[1] * up[1] + up[2] * up[2]).sqrt();
            let c = [
                dir[1] * up[2] - dir[2] * up[1],
                dir[2] * up[0] - dir[0] * up[2],
                dir[0] * up[1] - dir[1] * up[0],
            ];
            let s = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
            // Keep away from near-parallel up vectors, where the basis is ill-conditioned.
            (n > 0.1 && u > 0.1 && s > 0.05 * n * u)
                .then(|| Camera::look_at(eye, target, up, fovy, w, h).ok())
                .flatten()
        })
}

fn arb_trace(max_len: usize) -> impl Strategy<Value = Trace> {
    prop::collection::vec((0.0..128.0f64, 0.0..128.0f64), 1..max_len).prop_map(|pts| {
        Trace::from_pixels(pts.into_iter().map(|(x, y)| Pixel::new(x, y)))
            .expect("finite points make a trace")
    })
}

proptest! {
    #[test]
    fn unproject_then_project_is_identity(
        cam in arb_camera(),
        fu in 0.0..1.0f64,
        fv in 0.0..1.0f64,
        depth in 0.05..20.0f64,
    ) {
        let k = cam.intrinsics();
        let px = Pixel::new(fu * f64::from(k.width), fv * f64::from(k.height));
        let world = cam.unproject(px, depth).unwrap();
        let back = cam.project(world).unwrap();
        prop_assert!(close(back.x, px.x, 1e-7) && close(back.y, px.y, 1e-7), "{px:?} -> {back:?}");
        prop_assert!(close(cam.world_to_camera(world)[2], depth, 1e-9));
        // The point lies on the pixel's ray.
        let ray = cam.ray(px);
        let along = ray.at(depth / cam.world_to_camera(ray.at(1.0))[2]);
        prop_assert!((0..3).all(|i| close(along[i], world[i], 1e-7)));
    }

    #[test]
    fn project_then_unproject_is_identity(
        cam in arb_camera(),
        p in prop::array::uniform3(-5.0..5.0f64),
    ) {
        let depth = cam.world_to_camera(p)[2];
        match cam.project(p) {
            Some(px) => {
                prop_assert!(depth > 0.0);
                let back = cam.unproject(px, depth).unwrap();
                prop_assert!((0..3).all(|i| close(back[i], p[i], 1e-7)), "{p:?} -> {back:?}");
            }
            None => prop_assert!(depth <= 1e-9),
        }
    }

    #[test]
    fn points_behind_are_rejected(
        cam in arb_camera(),
        back in 0.0..10.0f64,
        side in prop::array::uniform2(-10.0..10.0f64),
    ) {
        let r = cam.rotation();
        let eye = cam.eye();
        let p = [0, 1, 2].map(|i| eye[i] - back * r[2][i] + side[0] * r[0][i] + side[1] * r[1][i]);
        prop_assert_eq!(cam.project(p), None);
    }

    #[test]
    fn resampling_keeps_endpoints_and_count(t in arb_trace(60), k in 2usize..80) {
        let r = t.resample_arc_length(k).unwrap();
        prop_assert_eq!(r.len(), k);
        prop_assert_eq!(r.first(), t.first());
        prop_assert_eq!(r.last(), t.last());
        // Evenly spaced: no gap longer than the whole path over (k - 1), plus rounding.
        let spacing = t.arc_length() / (k - 1) as f64;
        for w in r.points().windows(2) {
            prop_assert!(w[0].pixel.distance(w[1].pixel) <= spacing + 1e-9);
            prop_assert!(w[0].frame <= w[1].frame);
        }
        prop_assert!(r.arc_length() <= t.arc_length() + 1e-9);
    }

    #[test]
    fn release_subsampling_keeps_first(t in arb_trace(200), k in 1usize..60) {
        let s = t.subsample_release(k).unwrap();
        prop_assert_eq!(s.first(), t.first());
        let stride = (t.len() / k).max(1);
        prop_assert_eq!(s.len(), t.len().div_ceil(stride));
    }

    #[test]
    fn metrics_are_zero_on_identical_traces(t in arb_trace(60)) {
        let m = TraceMetrics::compute(&t, &t).unwrap();
        prop_assert_eq!(m, TraceMetrics { ade_px: 0.0, fde_px: 0.0, frechet_px: 0.0, dtw_px: 0.0 });
    }

    #[test]
    fn metrics_are_symmetric_where_they_should_be(a in arb_trace(40), b in arb_trace(40)) {
        prop_assert_eq!(metrics::fde(&a, &b).unwrap(), metrics::fde(&b, &a).unwrap());
        prop_assert_eq!(metrics::frechet(&a, &b).unwrap(), metrics::frechet(&b, &a).unwrap());
        let (d_ab, d_ba) = (metrics::dtw(&a, &b).unwrap(), metrics::dtw(&b, &a).unwrap());
        prop_assert!(close(d_ab, d_ba, 1e-9 * d_ab.max(1.0)));
        // Fréchet bounds: the endpoints must couple, and no coupling beats the best one.
        let f = metrics::frechet(&a, &b).unwrap();
        let first = a.first().unwrap().pixel.distance(b.first().unwrap().pixel);
        // Fréchet works with squared distances, hence the rounding slack.
        let slack = 1e-12 * f.max(1.0);
        prop_assert!(f + slack >= first && f + slack >= metrics::fde(&a, &b).unwrap());
        prop_assert!(d_ab + slack >= f);
        if a.len() == b.len() {
            prop_assert!(close(metrics::ade(&a, &b).unwrap(), metrics::ade(&b, &a).unwrap(), 1e-9));
        }
    }

    #[test]
    fn int_pixels_round_trip(pts in prop::collection::vec((-500i32..500, -500i32..500), 0..50)) {
        let ints: Vec<IntPixel> = pts.into_iter().map(|(x, y)| IntPixel::new(x, y)).collect();
        prop_assert_eq!(Trace::from_int_pixels(&ints).to_int(), ints);
    }
}
