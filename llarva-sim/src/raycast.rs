//! Closed-form ray casts on the renderer's primitives (balls, cuboids, capsules, cylinders), in
//! f64 and in world space, for the camera and shadow rays of [`crate::render`].
//!
//! parry's casts are general: each one moves the ray into the shape's frame in f32, and its
//! cylinder cast iterates (GJK). A frame casts tens of thousands of rays against the same few
//! shapes, so each collider is turned once into a [`Primitive`] (its pose as an f64 rotation
//! and centre) and every ray is solved in closed form. A shape the renderer has no closed form
//! for keeps parry's cast.

use glam::{DMat3, DVec3};
use rapier3d::prelude::Collider;

use crate::math::Pose;

/// A ray's first hit: the distance along the (unit) direction and the outward surface normal.
/// A ray that starts inside a solid hits it at distance 0 with the normal opposite to the ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Hit {
    pub t: f64,
    pub normal: DVec3,
}

/// A collider's shape placed in the world, ready for closed-form casts.
///
/// A cast takes the ray's origin in the shape's own frame ([`Primitive::local_origin`]), so
/// that the camera's rays, which all start at the eye, move it there once per frame.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Primitive {
    Ball {
        centre: DVec3,
        radius: f64,
    },
    /// `to_local` is the transpose of the box's axes (local = to_local · (world - centre)).
    Cuboid {
        centre: DVec3,
        to_local: DMat3,
        half: DVec3,
    },
    /// Around the segment from `a` to `a + axis`; `unit` is the axis normalized.
    Capsule {
        a: DVec3,
        axis: DVec3,
        unit: DVec3,
        radius: f64,
    },
    /// parry's cylinder: along the local y axis.
    Cylinder {
        centre: DVec3,
        to_local: DMat3,
        half_height: f64,
        radius: f64,
    },
}

impl Primitive {
    /// The collider's shape in the world, or `None` for shapes with no closed form here.
    pub(crate) fn of(collider: &Collider) -> Option<Primitive> {
        let pose = Pose::from_rapier(collider.position());
        let to_local = DMat3::from_quat(pose.rotation).transpose();
        let centre = pose.translation;
        let shape = collider.shape();
        if let Some(ball) = shape.as_ball() {
            return Some(Primitive::Ball {
                centre,
                radius: f64::from(ball.radius),
            });
        }
        if let Some(cuboid) = shape.as_cuboid() {
            return Some(Primitive::Cuboid {
                centre,
                to_local,
                half: cuboid.half_extents.as_dvec3(),
            });
        }
        if let Some(capsule) = shape.as_capsule() {
            let a = pose.transform_point(capsule.segment.a.as_dvec3());
            let axis = pose.transform_point(capsule.segment.b.as_dvec3()) - a;
            // A capsule of zero length is a ball.
            let Some(unit) = axis.try_normalize() else {
                return Some(Primitive::Ball {
                    centre: a,
                    radius: f64::from(capsule.radius),
                });
            };
            return Some(Primitive::Capsule {
                a,
                axis,
                unit,
                radius: f64::from(capsule.radius),
            });
        }
        if let Some(cylinder) = shape.as_cylinder() {
            return Some(Primitive::Cylinder {
                centre,
                to_local,
                half_height: f64::from(cylinder.half_height),
                radius: f64::from(cylinder.radius),
            });
        }
        None
    }

    /// A world point in the shape's frame, as [`Primitive::cast_local`] takes it: relative to
    /// the centre (to the capsule's first end), and turned into the shape's axes for boxes and
    /// cylinders.
    #[inline]
    pub(crate) fn local_origin(&self, origin: DVec3) -> DVec3 {
        match *self {
            Primitive::Ball { centre, .. } => origin - centre,
            Primitive::Cuboid {
                centre, to_local, ..
            }
            | Primitive::Cylinder {
                centre, to_local, ..
            } => to_local * (origin - centre),
            Primitive::Capsule { a, .. } => origin - a,
        }
    }

    /// The first hit of the ray `origin + t dir` (`dir` of unit length) with `t <= limit`.
    #[cfg(test)]
    pub(crate) fn cast(&self, origin: DVec3, dir: DVec3, limit: f64) -> Option<Hit> {
        self.cast_local(self.local_origin(origin), dir, limit)
    }

    /// [`Primitive::cast`] with the origin already in the shape's frame
    /// ([`Primitive::local_origin`]); `dir` and the hit's normal are in the world's.
    #[inline]
    pub(crate) fn cast_local(&self, p: DVec3, dir: DVec3, limit: f64) -> Option<Hit> {
        let hit = match *self {
            Primitive::Ball { radius, .. } => ball(p, dir, radius),
            Primitive::Cuboid { to_local, half, .. } => {
                let local = cuboid(p, to_local * dir, half)?;
                Some(Hit {
                    t: local.t,
                    normal: to_local.transpose() * local.normal,
                })
            }
            Primitive::Capsule {
                axis, unit, radius, ..
            } => capsule(p, dir, axis, unit, radius),
            Primitive::Cylinder {
                to_local,
                half_height,
                radius,
                ..
            } => {
                let local = cylinder(p, to_local * dir, half_height, radius)?;
                Some(Hit {
                    t: local.t,
                    normal: to_local.transpose() * local.normal,
                })
            }
        }?;
        (hit.t <= limit).then_some(hit)
    }
}

/// A sphere of `radius` at the origin, the ray from `p`.
#[inline]
fn ball(p: DVec3, d: DVec3, radius: f64) -> Option<Hit> {
    let c = p.length_squared() - radius * radius;
    if c <= 0.0 {
        return Some(inside(d));
    }
    let b = p.dot(d);
    let disc = b * b - c;
    if b > 0.0 || disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    Some(Hit {
        t,
        normal: (p + d * t) / radius,
    })
}

/// An axis-aligned box of half-extents `half` at the origin (the slab method).
#[inline]
fn cuboid(p: DVec3, d: DVec3, half: DVec3) -> Option<Hit> {
    let inv = d.recip();
    let t0 = (-half - p) * inv;
    let t1 = (half - p) * inv;
    let lo = t0.min(t1);
    let hi = t0.max(t1);
    let near = lo.max_element();
    let far = hi.min_element();
    // NaN (a ray in a face's plane) is no hit.
    if near.is_nan() || near > far || far < 0.0 {
        return None;
    }
    if near < 0.0 {
        return Some(inside(d));
    }
    // The face whose slab the ray entered last.
    let axis = if lo.x == near {
        0
    } else if lo.y == near {
        1
    } else {
        2
    };
    let mut normal = DVec3::ZERO;
    normal[axis] = -d[axis].signum();
    Some(Hit { t: near, normal })
}

/// A capsule around the segment from the origin to `axis` (`unit` its direction), the ray
/// from `oa`.
#[inline]
fn capsule(oa: DVec3, d: DVec3, axis: DVec3, unit: DVec3, radius: f64) -> Option<Hit> {
    let len = axis.dot(unit);
    let along_o = oa.dot(unit);
    // Inside: nearer the segment than the radius.
    let s = along_o.clamp(0.0, len);
    if (oa - unit * s).length_squared() <= radius * radius {
        return Some(inside(d));
    }
    let mut best: Option<Hit> = None;
    let mut keep = |hit: Option<Hit>| {
        if let Some(hit) = hit {
            if best.is_none_or(|b| hit.t < b.t) {
                best = Some(hit);
            }
        }
    };
    // The side: an infinite cylinder around the axis, kept between the ends.
    let dp = d - unit * d.dot(unit);
    let op = oa - unit * along_o;
    let qa = dp.length_squared();
    if qa > 1e-18 {
        let qb = op.dot(dp);
        let qc = op.length_squared() - radius * radius;
        let disc = qb * qb - qa * qc;
        if disc >= 0.0 {
            let t = (-qb - disc.sqrt()) / qa;
            let along = along_o + t * d.dot(unit);
            if t >= 0.0 && (0.0..=len).contains(&along) {
                keep(Some(Hit {
                    t,
                    normal: (op + dp * t) / radius,
                }));
            }
        }
    }
    // The ends: spheres. From outside every part, the first hit of the union is the nearest
    // of the parts' first hits.
    keep(ball(oa, d, radius));
    keep(ball(oa - axis, d, radius));
    best
}

/// A cylinder along y at the origin.
#[inline]
fn cylinder(p: DVec3, d: DVec3, half_height: f64, radius: f64) -> Option<Hit> {
    let r2 = radius * radius;
    if p.y.abs() <= half_height && p.x * p.x + p.z * p.z <= r2 {
        return Some(inside(d));
    }
    let mut best: Option<Hit> = None;
    let qa = d.x * d.x + d.z * d.z;
    if qa > 1e-18 {
        let qb = p.x * d.x + p.z * d.z;
        let qc = p.x * p.x + p.z * p.z - r2;
        let disc = qb * qb - qa * qc;
        if disc >= 0.0 {
            let t = (-qb - disc.sqrt()) / qa;
            let y = p.y + d.y * t;
            if t >= 0.0 && y.abs() <= half_height {
                best = Some(Hit {
                    t,
                    normal: DVec3::new(p.x + d.x * t, 0.0, p.z + d.z * t) / radius,
                });
            }
        }
    }
    if d.y != 0.0 {
        // The cap the ray comes to first is the one on the side it starts from.
        let side = if p.y > 0.0 { 1.0 } else { -1.0 };
        let t = (side * half_height - p.y) / d.y;
        if t >= 0.0 && best.is_none_or(|b| t < b.t) {
            let (x, z) = (p.x + d.x * t, p.z + d.z * t);
            if x * x + z * z <= r2 {
                best = Some(Hit {
                    t,
                    normal: DVec3::new(0.0, side, 0.0),
                });
            }
        }
    }
    best
}

fn inside(d: DVec3) -> Hit {
    Hit { t: 0.0, normal: -d }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{to_vector, Pose};
    use glam::DQuat;
    use proptest::prelude::*;
    use rapier3d::prelude::{ColliderBuilder, Ray};

    proptest! {
        /// Each closed form finds what parry's cast finds: hit or miss, distance and normal,
        /// up to f32 rounding and rays that graze an edge.
        #[test]
        fn closed_forms_agree_with_parry(
            kind in 0usize..4,
            size in 0.01f32..0.2,
            at in prop::array::uniform3(-0.3f64..0.3),
            turn in prop::array::uniform3(-3.2f64..3.2),
            from in prop::array::uniform3(-1.0f64..1.0),
            towards in prop::array::uniform3(-0.05f64..0.05),
        ) {
            let builder = match kind {
                0 => ColliderBuilder::ball(size),
                1 => ColliderBuilder::cuboid(size, 0.5 * size, 2.0 * size),
                2 => ColliderBuilder::capsule_from_endpoints(
                    glam::Vec3::new(0.0, 0.0, -size),
                    glam::Vec3::new(0.3 * size, 0.0, size),
                    0.5 * size,
                ),
                _ => ColliderBuilder::cylinder(size, 0.7 * size),
            };
            let collider = builder
                .position(
                    Pose::new(
                        DVec3::from_array(at),
                        DQuat::from_euler(glam::EulerRot::XYZ, turn[0], turn[1], turn[2]),
                    )
                    .to_rapier(),
                )
                .build();
            let primitive = Primitive::of(&collider);
            prop_assert!(primitive.is_some());
            let primitive = primitive.unwrap_or(Primitive::Ball { centre: DVec3::ZERO, radius: 0.0 });
            // Outside the shape (at least 2 m away), aimed near its centre.
            let origin = DVec3::from_array(at) + DVec3::from_array(from).normalize_or(DVec3::X) * 2.0;
            let dir = (DVec3::from_array(at) + DVec3::from_array(towards) * (f64::from(size) * 40.0)
                - origin)
                .normalize();
            let ray = Ray::new(to_vector(origin), to_vector(dir));
            // The reference: parry's cast, but for cylinders, whose cast in parry iterates
            // (GJK) and can stop a centimetre off, a march along the ray.
            let theirs = if kind == 3 {
                march(&primitive, origin, dir)
            } else {
                collider
                    .shape()
                    .cast_ray_and_get_normal(collider.position(), &ray, 10.0, true)
                    .map(|h| Hit {
                        t: f64::from(h.time_of_impact),
                        normal: h.normal.as_dvec3(),
                    })
            };
            let ours = primitive.cast(origin, dir, 10.0);
            match (theirs, ours) {
                (Some(h), Some(o)) => {
                    // parry's f32 distance is off by ~1e-5 m head on, and by that over the
                    // cosine of the incidence for a ray that grazes the surface.
                    let grazing = o.normal.dot(dir).abs().max(0.01);
                    prop_assert!(
                        (h.t - o.t).abs() < 1e-4 / grazing,
                        "distance {} against {} (incidence cosine {grazing})", h.t, o.t
                    );
                    // The closed form's hit is on the surface.
                    let d = signed_distance(&primitive, origin + dir * o.t);
                    prop_assert!(d.abs() < 1e-9, "{d} m from the surface");
                    // Normals agree except at edges, where either face is right.
                    let at_edge = kind == 1 || kind == 3;
                    prop_assert!(at_edge || h.normal.dot(o.normal) > 0.999, "{} against {}", h.normal, o.normal);
                    prop_assert!((o.normal.length() - 1.0).abs() < 1e-9);
                }
                (None, None) => {}
                (theirs, ours) => {
                    // Only a ray that grazes the surface may be seen one way by the reference
                    // and the other by the closed form: then the hit is within rounding (or
                    // the march's step) of the silhouette.
                    let e = 1e-4;
                    let grazing = [0.0, e, -e].iter().any(|&e| {
                        let wider = primitive_grown(&primitive, e);
                        wider.cast(origin, dir, 10.0).is_some() != ours.is_some()
                    });
                    prop_assert!(grazing, "parry {theirs:?}, closed form {ours:?}");
                }
            }
        }
    }

    /// The first point of the ray inside the primitive, by steps of 0.1 mm from 1.5 to
    /// 2.5 m (the test's shapes lie about 2 m away), then bisection; the normal is left zero.
    fn march(p: &Primitive, origin: DVec3, dir: DVec3) -> Option<Hit> {
        let inside = |t: f64| signed_distance(p, origin + dir * t) <= 0.0;
        let mut t = 1.5;
        while t < 2.5 {
            if inside(t + 1e-4) {
                let (mut lo, mut hi) = (t, t + 1e-4);
                for _ in 0..40 {
                    let mid = 0.5 * (lo + hi);
                    if inside(mid) {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                return Some(Hit {
                    t: hi,
                    normal: DVec3::ZERO,
                });
            }
            t += 1e-4;
        }
        None
    }

    /// How far a point is outside the primitive's surface (negative inside), metres.
    fn signed_distance(p: &Primitive, x: DVec3) -> f64 {
        let local = p.local_origin(x);
        match *p {
            Primitive::Ball { radius, .. } => local.length() - radius,
            Primitive::Cuboid { half, .. } => {
                let q = local.abs() - half;
                q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
            }
            Primitive::Capsule {
                axis, unit, radius, ..
            } => {
                let s = local.dot(unit).clamp(0.0, axis.length());
                (local - unit * s).length() - radius
            }
            Primitive::Cylinder {
                half_height,
                radius,
                ..
            } => {
                let q = glam::DVec2::new(
                    glam::DVec2::new(local.x, local.z).length() - radius,
                    local.y.abs() - half_height,
                );
                q.max(glam::DVec2::ZERO).length() + q.max_element().min(0.0)
            }
        }
    }

    /// The primitive grown by `e` metres, to tell grazing rays from real disagreements.
    fn primitive_grown(p: &Primitive, e: f64) -> Primitive {
        match *p {
            Primitive::Ball { centre, radius } => Primitive::Ball {
                centre,
                radius: radius + e,
            },
            Primitive::Cuboid {
                centre,
                to_local,
                half,
            } => Primitive::Cuboid {
                centre,
                to_local,
                half: half + e,
            },
            Primitive::Capsule {
                a,
                axis,
                unit,
                radius,
            } => Primitive::Capsule {
                a,
                axis,
                unit,
                radius: radius + e,
            },
            Primitive::Cylinder {
                centre,
                to_local,
                half_height,
                radius,
            } => Primitive::Cylinder {
                centre,
                to_local,
                half_height: half_height + e,
                radius: radius + e,
            },
        }
    }

    #[test]
    fn rays_from_inside_hit_at_zero_and_rays_away_miss() {
        let shapes = [
            Primitive::Ball {
                centre: DVec3::ZERO,
                radius: 0.1,
            },
            Primitive::Cuboid {
                centre: DVec3::ZERO,
                to_local: DMat3::IDENTITY,
                half: DVec3::splat(0.1),
            },
            Primitive::Capsule {
                a: DVec3::new(0.0, 0.0, -0.1),
                axis: DVec3::new(0.0, 0.0, 0.2),
                unit: DVec3::Z,
                radius: 0.1,
            },
            Primitive::Cylinder {
                centre: DVec3::ZERO,
                to_local: DMat3::IDENTITY,
                half_height: 0.1,
                radius: 0.1,
            },
        ];
        for shape in shapes {
            let hit = shape.cast(DVec3::new(0.01, 0.02, 0.0), DVec3::X, 1.0);
            assert_eq!(hit.map(|h| h.t), Some(0.0), "{shape:?}");
            // From outside, looking away.
            assert_eq!(
                shape.cast(DVec3::new(0.5, 0.0, 0.0), DVec3::X, 1.0),
                None,
                "{shape:?}"
            );
            // From outside, looking at it: the near face at 0.4 (0.5 - 0.1).
            let hit = shape.cast(DVec3::new(0.5, 0.0, 0.0), -DVec3::X, 1.0);
            assert!(
                hit.is_some_and(|h| (h.t - 0.4).abs() < 1e-12 && h.normal.x > 0.999),
                "{shape:?}: {hit:?}"
            );
            // Beyond the limit.
            assert_eq!(
                shape.cast(DVec3::new(0.5, 0.0, 0.0), -DVec3::X, 0.3),
                None,
                "{shape:?}"
            );
        }
    }
}
