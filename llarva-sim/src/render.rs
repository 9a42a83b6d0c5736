//! A deterministic CPU renderer: one ray per pixel cast against rapier's colliders (exact
//! closed-form casts in f64 for the primitive shapes, culled by screen tiles, by each
//! collider's box and by distance), flat colours with Lambert shading and optional hard
//! shadows, with depth and segmentation images alongside. Rows are rendered on rayon's global
//! pool (`RAYON_NUM_THREADS` sets its size); the bytes do not depend on it.
//!
//! No GPU, no meshes, no textures: what is seen is exactly what collides (plus marker shapes), in
//! the colour the scene gave it. The same world and camera give the same bytes.

use glam::DVec3;
use image::{GrayImage, Luma, Rgb as RgbPixel, RgbImage};
use llarva_trace::Camera;
use rapier3d::prelude::{Collider, ColliderHandle, Ray};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::math::to_vector;
use crate::raycast::Primitive;
use crate::{Rgb, World, SEGMENT_BACKGROUND};

/// Shading settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RenderSettings {
    /// Colour where a ray hits nothing.
    pub background: Rgb,
    /// Direction towards the light, world frame (normalized when used).
    pub light_direction: DVec3,
    /// Light that reaches every surface, 0 to 1.
    pub ambient: f64,
    /// Whether surfaces facing the light but blocked from it are darkened.
    pub shadows: bool,
    /// Rays stop after this distance, metres.
    pub max_depth_m: f64,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            background: [24, 28, 36],
            light_direction: DVec3::new(0.5, 0.3, 1.0),
            ambient: 0.35,
            // Off by default: shadow rays cost two thirds again a frame (about 1,200 instead of
            // 2,000 frames per second at 128 x 128 on the 2-core machine), and the models were
            // trained without them.
            shadows: false,
            max_depth_m: 20.0,
        }
    }
}

/// One rendered view: colour, depth and segmentation, row-major, `width x height`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Shaded colour image.
    pub rgb: RgbImage,
    /// Depth along the optical axis (camera z) in metres; `f32::INFINITY` where nothing is hit.
    pub depth_m: Vec<f32>,
    /// Segment id per pixel: [`SEGMENT_BACKGROUND`], [`crate::SEGMENT_TABLE`],
    /// [`crate::SEGMENT_ROBOT`], or [`crate::SEGMENT_FIRST_OBJECT`] plus the object's index.
    pub segmentation: Vec<u16>,
}

impl Frame {
    /// Image width, pixels.
    pub fn width(&self) -> u32 {
        self.rgb.width()
    }

    /// Image height, pixels.
    pub fn height(&self) -> u32 {
        self.rgb.height()
    }

    /// The depth as an 8-bit image for viewing: `near_m` white to `far_m` black, background black.
    pub fn depth_image(&self, near_m: f32, far_m: f32) -> GrayImage {
        let span = (far_m - near_m).max(1e-6);
        GrayImage::from_fn(self.width(), self.height(), |x, y| {
            let d = self.depth_m[(y * self.width() + x) as usize];
            let v = if d.is_finite() {
                (255.0 * (1.0 - ((d - near_m) / span).clamp(0.0, 1.0))).round() as u8
            } else {
                0
            };
            Luma([v])
        })
    }

    /// The named objects of `world` this frame shows, each at the centre of its visible
    /// pixels, in the world's object order; objects with no visible pixel or no name are left
    /// out. These are the labels of a grounding target ("where is the purple sphere?"): unlike
    /// a projected centre, a hidden object is absent and a half-hidden one is where it is seen.
    ///
    /// ```
    /// use llarva_sim::{CameraSpec, Env, EnvConfig, Task};
    /// let mut env = Env::new(EnvConfig { camera: CameraSpec::front().with_size(64, 64), ..EnvConfig::default() })?;
    /// let observation = env.reset(Task::ReachTarget, 3)?;
    /// let frame = observation.frame.as_ref().unwrap();
    /// let seen = frame.visible_objects(env.world().unwrap());
    /// assert!(seen.iter().filter(|o| o.name.ends_with(" sphere")).count() >= 2);
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn visible_objects(&self, world: &World) -> Vec<VisibleObject> {
        let objects = world.objects();
        // Sums of x, y and the pixel count per object index.
        let mut sums = vec![(0f64, 0f64, 0u32); objects.len()];
        let width = self.width().max(1) as usize;
        for (i, &id) in self.segmentation.iter().enumerate() {
            if let Some(k) = id.checked_sub(crate::SEGMENT_FIRST_OBJECT) {
                if let Some(sum) = sums.get_mut(usize::from(k)) {
                    sum.0 += (i % width) as f64 + 0.5;
                    sum.1 += (i / width) as f64 + 0.5;
                    sum.2 += 1;
                }
            }
        }
        objects
            .iter()
            .zip(sums)
            .enumerate()
            .filter(|(_, (object, (_, _, n)))| *n > 0 && !object.name.is_empty())
            .map(|(k, (object, (x, y, n)))| VisibleObject {
                name: object.name.clone(),
                x: x / f64::from(n),
                y: y / f64::from(n),
                pixels: n,
                position: world
                    .object_pose(crate::ObjectHandle(k))
                    .ok()
                    .map(|pose| pose.translation.to_array()),
            })
            .collect()
    }

    /// The segmentation as a false-colour image for viewing (a fixed colour per id).
    pub fn segmentation_image(&self) -> RgbImage {
        RgbImage::from_fn(self.width(), self.height(), |x, y| {
            let id = self.segmentation[(y * self.width() + x) as usize];
            if id == SEGMENT_BACKGROUND {
                return RgbPixel([0, 0, 0]);
            }
            // A multiplicative hash spreads neighbouring ids over the colour cube.
            let h = u32::from(id).wrapping_mul(2_654_435_761);
            RgbPixel([
                (h >> 24) as u8 | 0x30,
                (h >> 16) as u8 | 0x30,
                (h >> 8) as u8 | 0x30,
            ])
        })
    }
}

/// An object seen in a [`Frame`]: its name and the centre of its visible pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisibleObject {
    /// The object's name in the scene ("purple sphere", "top drawer").
    pub name: String,
    /// Column of the centre of its visible pixels (0 at the left edge of the image).
    pub x: f64,
    /// Row of the centre of its visible pixels (0 at the top edge).
    pub y: f64,
    /// How many pixels show it.
    pub pixels: u32,
    /// Where its origin is when the frame is taken (a sphere's centre), world frame, metres:
    /// a dense 3-D target the renderer gives for every object seen (absent in episodes
    /// written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<[f64; 3]>,
}

/// Renders `world` through `camera`: one ray through each pixel's centre.
///
/// ```
/// use llarva_sim::{render, Camera, RenderSettings, World};
///
/// let world = World::builder().build()?;
/// let camera = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 32, 32)?;
/// let frame = render(&world, &camera, &RenderSettings::default());
/// assert_eq!((frame.width(), frame.height()), (32, 32));
/// // The same world and camera give the same bytes.
/// assert_eq!(frame, render(&world, &camera, &RenderSettings::default()));
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
pub fn render(world: &World, camera: &Camera, settings: &RenderSettings) -> Frame {
    let k = camera.intrinsics();
    let (width, height) = (k.width as usize, k.height as usize);
    let n = width * height;
    let mut rgb = vec![0u8; 3 * n];
    let mut depth_m = vec![f32::INFINITY; n];
    let mut segmentation = vec![SEGMENT_BACKGROUND; n];
    let light = settings.light_direction.try_normalize().unwrap_or(DVec3::Z);
    let forward = DVec3::from_array(camera.rotation()[2]);
    let eye = DVec3::from_array(camera.eye());
    let max_toi = settings.max_depth_m;
    let light_inv = light.recip();
    let scene = Binned::new(world, camera, light, settings.shadows);
    // A pixel's ray through its centre, as `Camera::ray` makes it: the camera's axes (the
    // rows of its rotation) weighted by the pixel's normalized image coordinates.
    let axes = camera.rotation().map(DVec3::from_array);
    let across: Vec<f64> = (0..width).map(|x| (x as f64 + 0.5 - k.cx) / k.fx).collect();
    let pixel = |x: usize, y: usize, down: DVec3| -> ([u8; 3], f32, u16) {
        let dir = (axes[0] * across[x] + down).normalize();
        let Some((collider, toi, mut normal)) = scene.camera_hit(x, y, dir, max_toi) else {
            return (settings.background, f32::INFINITY, SEGMENT_BACKGROUND);
        };
        let (colour, segment) = world
            .colours
            .get(collider.user_data as usize)
            .copied()
            .unwrap_or(([255, 0, 255], SEGMENT_BACKGROUND));
        if normal.dot(dir) > 0.0 {
            normal = -normal;
        }
        let mut diffuse = normal.dot(light).max(0.0);
        if settings.shadows && diffuse > 0.0 {
            let point = eye + dir * toi + normal * 1e-3;
            if scene.occluded(point, light, light_inv, max_toi) {
                diffuse *= 0.25;
            }
        }
        // A little light from the camera keeps faces turned from the sun readable.
        let fill = 0.15 * (-normal.dot(dir)).max(0.0);
        let shade = (settings.ambient + (1.0 - settings.ambient) * diffuse * 0.85 + fill).min(1.0);
        // Rounded to nearest (shade is in [0, 1], so the value is never negative).
        let rgb = colour.map(|ch| (f64::from(ch) * shade + 0.5).min(255.0) as u8);
        (rgb, (toi * dir.dot(forward)) as f32, segment)
    };
    // Rows on rayon's pool: every pixel is computed on its own, so the bytes are the same on
    // any number of threads.
    rgb.par_chunks_mut(3 * width)
        .zip(depth_m.par_chunks_mut(width))
        .zip(segmentation.par_chunks_mut(width))
        .enumerate()
        .for_each(|(y, ((rgb_row, depth_row), segment_row))| {
            let down = axes[1] * ((y as f64 + 0.5 - k.cy) / k.fy) + axes[2];
            for x in 0..width {
                let (c, d, s) = pixel(x, y, down);
                rgb_row[3 * x..3 * x + 3].copy_from_slice(&c);
                depth_row[x] = d;
                segment_row[x] = s;
            }
        });
    let rgb = RgbImage::from_raw(k.width, k.height, rgb).unwrap_or_default();
    Frame {
        rgb,
        depth_m,
        segmentation,
    }
}

/// How much each collider's box is grown for the cheap test before an exact ray cast, metres:
/// far more than the f32 rounding of a cast, far less than any shape.
const BOX_MARGIN: f64 = 1e-4;

/// Where a ray `origin + t dir` (with `inv` = 1 / dir per axis) is inside a box, as the span
/// `[t_in, t_out]`, or `None` when it misses the box before `limit`.
fn ray_box(origin: DVec3, inv: DVec3, b: &Option<[DVec3; 2]>, limit: f64) -> Option<(f64, f64)> {
    let Some(b) = b else {
        return Some((0.0, limit));
    };
    let t0 = (b[0] - origin) * inv;
    let t1 = (b[1] - origin) * inv;
    let near = t0.min(t1).max_element().max(0.0);
    let far = t0.max(t1).min_element().min(limit);
    // NaN (a ray along a face) compares false: keep the shape, never skip it by mistake.
    if near > far {
        None
    } else {
        Some((near, far))
    }
}

/// Side of a screen tile, pixels.
const TILE: usize = 8;
/// Cells of the light-space grid for shadow rays, per side.
const SHADOW_CELLS: usize = 32;

/// The scene's colliders binned by where they can appear: screen tiles for camera rays, and a
/// grid across the light direction for shadow rays. A ray is then tested only against the few
/// shapes its tile or cell lists (closed-form casts, [`Primitive`]; parry's for other shapes),
/// instead of walking the whole tree for every pixel. A tile lists its colliders nearest the
/// eye first, and the nearest hit wins with ties going to the first in handle order, so the
/// result does not depend on anything but the scene.
struct Binned<'a> {
    colliders: Vec<&'a Collider>,
    /// Each collider's world box, grown by [`BOX_MARGIN`], for the shapes cast in closed form
    /// (`primitives`): a ray that misses the box misses the shape, so the exact cast is
    /// skipped and the answer does not change, only its cost. `None` for the others.
    boxes: Vec<Option<[DVec3; 2]>>,
    /// Each collider's shape in the world for closed-form casts ([`Primitive`]); `None` for a
    /// shape that keeps parry's cast.
    primitives: Vec<Option<Primitive>>,
    /// The camera's eye, world frame.
    eye: DVec3,
    /// The camera's eye in each primitive's frame ([`Primitive::local_origin`]): every camera
    /// ray starts there.
    eye_local: Vec<DVec3>,
    tiles_x: usize,
    /// Per screen tile, the colliders whose box can appear in it, nearest the eye first.
    tiles: Vec<Vec<usize>>,
    /// How far the eye is from each collider's box (0 without a box), metres.
    eye_distance: Vec<f64>,
    /// Shadow grid: two axes across the light, the grid's extent along them, and the cells.
    light_axes: [DVec3; 2],
    light_min: [f64; 2],
    light_cell: [f64; 2],
    cells: Vec<Vec<usize>>,
    /// How far towards the light each collider's box reaches (its top when the light is above
    /// the horizon): nothing that ends before a point can shade it.
    light_reach: Vec<f64>,
}

impl<'a> Binned<'a> {
    fn new(world: &'a World, camera: &Camera, light: DVec3, shadows: bool) -> Self {
        let k = camera.intrinsics();
        let eye = DVec3::from_array(camera.eye());
        let tiles_x = (k.width as usize).div_ceil(TILE);
        let tiles_y = (k.height as usize).div_ceil(TILE);
        let mut tiles = vec![Vec::new(); tiles_x * tiles_y];
        let mut colliders: Vec<(ColliderHandle, &Collider)> =
            world.physics.colliders.iter().collect();
        colliders.sort_by_key(|(h, _)| h.into_raw_parts());
        let colliders: Vec<&Collider> = colliders.into_iter().map(|(_, c)| c).collect();
        let mut boxes = Vec::with_capacity(colliders.len());
        let mut world_boxes = Vec::with_capacity(colliders.len());
        let mut primitives = Vec::with_capacity(colliders.len());
        for (index, collider) in colliders.iter().enumerate() {
            let aabb = collider.compute_aabb();
            let (lo, hi) = (aabb.mins.as_dvec3(), aabb.maxs.as_dvec3());
            let primitive = Primitive::of(collider);
            world_boxes.push(
                primitive
                    .is_some()
                    .then(|| [lo - BOX_MARGIN, hi + BOX_MARGIN]),
            );
            primitives.push(primitive);
            let corners = corners(lo, hi);
            boxes.push(corners);
            // Screen rectangle of the box; a box reaching behind the camera may be anywhere.
            let mut lo = [f64::INFINITY; 2];
            let mut hi = [f64::NEG_INFINITY; 2];
            let mut everywhere = false;
            for c in &corners {
                if camera.world_to_camera(c.to_array())[2] <= 1e-3 {
                    everywhere = true;
                    break;
                }
                if let Some(p) = camera.project(c.to_array()) {
                    lo = [lo[0].min(p.x), lo[1].min(p.y)];
                    hi = [hi[0].max(p.x), hi[1].max(p.y)];
                }
            }
            let (tx0, tx1, ty0, ty1) = if everywhere {
                (0, tiles_x - 1, 0, tiles_y - 1)
            } else {
                if hi[0] < 0.0
                    || hi[1] < 0.0
                    || lo[0] >= f64::from(k.width)
                    || lo[1] >= f64::from(k.height)
                {
                    continue;
                }
                let tile = |v: f64, n: usize| ((v.max(0.0) as usize) / TILE).min(n - 1);
                (
                    tile(lo[0], tiles_x),
                    tile(hi[0], tiles_x),
                    tile(lo[1], tiles_y),
                    tile(hi[1], tiles_y),
                )
            };
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    tiles[ty * tiles_x + tx].push(index);
                }
            }
        }
        // Each tile's colliders nearest first, by how far the eye is from their box (no ray
        // meets a shape before that distance): once a hit is nearer than the next one's
        // distance, the rest cannot be hit first. Shapes without a box have distance 0.
        let eye_distance: Vec<f64> = world_boxes
            .iter()
            .map(|b| {
                b.map_or(0.0, |[lo, hi]: [DVec3; 2]| {
                    (eye.clamp(lo, hi) - eye).length()
                })
            })
            .collect();
        for list in &mut tiles {
            list.sort_by(|&a, &b| eye_distance[a].total_cmp(&eye_distance[b]).then(a.cmp(&b)));
        }
        // Shadow grid: project every box onto the plane across the light.
        let a = light.any_orthonormal_vector();
        let light_axes = [a, light.cross(a)];
        let mut light_min = [f64::INFINITY; 2];
        let mut light_max = [f64::NEG_INFINITY; 2];
        let mut spans = Vec::with_capacity(boxes.len());
        let light_reach: Vec<f64> = boxes
            .iter()
            .map(|cs| {
                cs.iter()
                    .map(|c| c.dot(light))
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect();
        for corners in &boxes {
            let mut lo = [f64::INFINITY; 2];
            let mut hi = [f64::NEG_INFINITY; 2];
            for c in corners {
                for j in 0..2 {
                    let v = c.dot(light_axes[j]);
                    lo[j] = lo[j].min(v);
                    hi[j] = hi[j].max(v);
                }
            }
            for j in 0..2 {
                light_min[j] = light_min[j].min(lo[j]);
                light_max[j] = light_max[j].max(hi[j]);
            }
            spans.push((lo, hi));
        }
        let light_cell =
            [0, 1].map(|j| ((light_max[j] - light_min[j]) / SHADOW_CELLS as f64).max(1e-6));
        let mut cells = vec![
            Vec::new();
            if shadows {
                SHADOW_CELLS * SHADOW_CELLS
            } else {
                0
            }
        ];
        if shadows {
            let cell = |v: f64, j: usize| {
                (((v - light_min[j]) / light_cell[j]).max(0.0) as usize).min(SHADOW_CELLS - 1)
            };
            for (index, (lo, hi)) in spans.iter().enumerate() {
                // Markers cast no shadow.
                if colliders[index].is_sensor() {
                    continue;
                }
                for cy in cell(lo[1], 1)..=cell(hi[1], 1) {
                    for cx in cell(lo[0], 0)..=cell(hi[0], 0) {
                        cells[cy * SHADOW_CELLS + cx].push(index);
                    }
                }
            }
        }
        Self {
            colliders,
            boxes: world_boxes,
            eye,
            eye_local: primitives
                .iter()
                .map(|p| p.map_or(eye, |p| p.local_origin(eye)))
                .collect(),
            primitives,
            tiles_x,
            tiles,
            eye_distance,
            light_axes,
            light_min,
            light_cell,
            cells,
            light_reach,
        }
    }

    /// The nearest collider the camera ray `eye + t dir` (unit `dir`) of pixel `(x, y)` hits
    /// before `max_toi`, its distance and its normal; ties go to the first in handle order.
    /// Only camera rays: the eye's place in each shape's frame and its distance to each box
    /// are computed once, in [`Binned::new`].
    fn camera_hit(
        &self,
        x: usize,
        y: usize,
        dir: DVec3,
        max_toi: f64,
    ) -> Option<(&'a Collider, f64, DVec3)> {
        let list = self.tiles.get((y / TILE) * self.tiles_x + x / TILE)?;
        // The hit so far: collider index, distance, normal.
        let mut best: Option<(usize, f64, DVec3)> = None;
        let inv = dir.recip();
        for &index in list {
            let limit = best.map_or(max_toi, |(_, t, _)| t);
            if self.eye_distance[index] > limit + BOX_MARGIN {
                break;
            }
            if ray_box(self.eye, inv, &self.boxes[index], limit + BOX_MARGIN).is_none() {
                continue;
            }
            let hit = match &self.primitives[index] {
                Some(p) => p
                    .cast_local(self.eye_local[index], dir, limit)
                    .map(|h| (h.t, h.normal)),
                None => {
                    let c = self.colliders[index];
                    c.shape()
                        .cast_ray_and_get_normal(
                            c.position(),
                            &Ray::new(to_vector(self.eye), to_vector(dir)),
                            limit as f32,
                            true,
                        )
                        .map(|h| (f64::from(h.time_of_impact), h.normal.as_dvec3()))
                }
            };
            if let Some((t, normal)) = hit {
                // The nearest hit; at equal distance the collider first in handle order.
                let better = best.is_none_or(|(i, bt, _)| t < bt || (t == bt && index < i));
                if better {
                    best = Some((index, t, normal));
                }
            }
        }
        best.map(|(index, t, normal)| (self.colliders[index], t, normal))
    }

    /// Whether something that casts shadows lies between `point` and the light (`light_inv`
    /// is `1 / light` per axis).
    fn occluded(&self, point: DVec3, light: DVec3, light_inv: DVec3, max_toi: f64) -> bool {
        let cell = |j: usize| {
            let v = (point.dot(self.light_axes[j]) - self.light_min[j]) / self.light_cell[j];
            (v >= 0.0 && v < SHADOW_CELLS as f64).then_some(v as usize)
        };
        let (Some(cx), Some(cy)) = (cell(0), cell(1)) else {
            return false;
        };
        let along = if light.z > 0.0 {
            point.z
        } else {
            point.dot(light)
        };
        self.cells[cy * SHADOW_CELLS + cx].iter().any(|&index| {
            if self.light_reach[index] <= along {
                return false;
            }
            if ray_box(point, light_inv, &self.boxes[index], max_toi).is_none() {
                return false;
            }
            match &self.primitives[index] {
                Some(p) => p
                    .cast_local(p.local_origin(point), light, max_toi)
                    .is_some(),
                None => {
                    let c = self.colliders[index];
                    c.shape()
                        .cast_ray(
                            c.position(),
                            &Ray::new(to_vector(point), to_vector(light)),
                            max_toi as f32,
                            true,
                        )
                        .is_some()
                }
            }
        })
    }
}

fn corners(lo: DVec3, hi: DVec3) -> [DVec3; 8] {
    std::array::from_fn(|i| {
        DVec3::new(
            if i & 1 == 0 { lo.x } else { hi.x },
            if i & 2 == 0 { lo.y } else { hi.y },
            if i & 4 == 0 { lo.z } else { hi.z },
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::to_vector;
    use crate::math::Pose;
    use glam::DQuat;
    use proptest::prelude::*;
    use rapier3d::prelude::ColliderBuilder;

    #[test]
    fn the_frame_does_not_depend_on_the_thread_count() -> Result<(), Box<dyn std::error::Error>> {
        let mut world = World::builder().build()?;
        crate::Scene::build(crate::Task::PushButtons, &mut world, 3)?;
        let camera = crate::CameraSpec::front().camera()?;
        let settings = RenderSettings {
            shadows: true,
            ..RenderSettings::default()
        };
        let on = |threads: usize| -> Result<Frame, Box<dyn std::error::Error>> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            Ok(pool.install(|| render(&world, &camera, &settings)))
        };
        let one = on(1)?;
        assert_eq!(one, on(3)?);
        // Something was drawn: the buttons' cylinders and the arm's capsules among others.
        assert!(
            one.segmentation
                .iter()
                .filter(|s| **s != SEGMENT_BACKGROUND)
                .count()
                > 1000
        );
        Ok(())
    }

    proptest! {
        /// The box test before an exact cast never skips a shape the cast would hit.
        #[test]
        fn the_box_test_never_skips_a_hit(
            kind in 0usize..3,
            size in 0.005f32..0.2,
            at in prop::array::uniform3(-0.3f64..0.3),
            turn in prop::array::uniform3(-3.2f32..3.2),
            from in prop::array::uniform3(-1.0f64..1.0),
            towards in prop::array::uniform3(-0.05f64..0.05),
        ) {
            let builder = match kind {
                0 => ColliderBuilder::ball(size),
                1 => ColliderBuilder::cuboid(size, 0.5 * size, 2.0 * size),
                _ => ColliderBuilder::capsule_z(size, 0.5 * size),
            };
            let collider = builder
                .position(
                    Pose::new(
                        DVec3::from_array(at),
                        DQuat::from_euler(
                            glam::EulerRot::XYZ,
                            turn[0].into(),
                            turn[1].into(),
                            turn[2].into(),
                        ),
                    )
                    .to_rapier(),
                )
                .build();
            let aabb = collider.compute_aabb();
            let b = Some([
                aabb.mins.as_dvec3() - BOX_MARGIN,
                aabb.maxs.as_dvec3() + BOX_MARGIN,
            ]);
            let origin = DVec3::from_array(from) * 2.0;
            // Aim near the shape's centre, so that about half the rays hit it.
            let dir = (DVec3::from_array(at) + DVec3::from_array(towards) * (size as f64 * 40.0)
                - origin)
                .normalize();
            let ray = Ray::new(to_vector(origin), to_vector(dir));
            let o = DVec3::new(ray.origin.x.into(), ray.origin.y.into(), ray.origin.z.into());
            let inv = DVec3::new(ray.dir.x.into(), ray.dir.y.into(), ray.dir.z.into()).recip();
            if let Some(hit) = collider
                .shape()
                .cast_ray_and_get_normal(collider.position(), &ray, 10.0, true)
            {
                let span = ray_box(o, inv, &b, 10.0);
                prop_assert!(span.is_some(), "hit at {} skipped", hit.time_of_impact);
                let (near, far) = span.unwrap_or_default();
                let t = f64::from(hit.time_of_impact);
                prop_assert!(near <= t && t <= far, "hit at {t} outside [{near}, {far}]");
            }
        }
    }
}
