//! A small ray-casting renderer of boxes, spheres, capsules and planes seen by pinhole RGB-D
//! cameras. Primitives are binned into 16x16 pixel tiles by their projected bounds, so a pixel
//! only tests the primitives that can cover it; shading happens once, for the nearest hit.

use crate::math::{Mat3, Vec3, v3};
use crate::rng;
use mvsa_domain::RgbdFrame;

/// Most primitives in one scene.
pub const MAX_PRIMS: usize = 128;
/// Most labelled objects in one scene (object ids are bits of a u64 mask while labelling).
pub const MAX_OBJECTS: usize = 64;
const NEAR_M: f32 = 0.05;
const TILE: usize = 16;

/// Geometry of a primitive, in world coordinates (metres, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Sphere {
        c: Vec3,
        r: f32,
    },
    /// Oriented box; `rot` is world_from_local.
    Box {
        c: Vec3,
        half: Vec3,
        rot: Mat3,
    },
    /// Segment `a`-`b` swept by radius `r`.
    Capsule {
        a: Vec3,
        b: Vec3,
        r: f32,
    },
    /// Infinite plane through `p` with normal `n` (unit).
    Plane {
        p: Vec3,
        n: Vec3,
    },
}

/// Surface pattern on top of the base colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Texture {
    Plain,
    /// World-space checkerboard on x/y with tile `size` metres.
    Checker {
        size: f32,
        contrast: f32,
    },
    /// Stripes across world axis `axis` with `period` metres.
    Stripes {
        axis: Vec3,
        period: f32,
        contrast: f32,
    },
    /// Onion skin with meridian lines; `rot` is world_from_onion. A blemish is a dark patch
    /// around local direction `blemish_dir` of angular radius `acos(blemish_cos)`.
    Onion {
        rot: Mat3,
        blemish_dir: Vec3,
        blemish_cos: f32,
        blemished: bool,
    },
}

/// One primitive: geometry, colour (display RGB 0..1), texture and labelled object id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prim {
    pub shape: Shape,
    pub color: Vec3,
    pub texture: Texture,
    pub object: u8,
}

/// What a labelled object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ObjectKind {
    /// Furniture, walls, floor: never labelled.
    #[default]
    Static,
    /// The expert's body and arm (not the end-effector).
    ExpertBody,
    /// The expert's hand: the end-effector.
    Hand,
    Onion {
        index: u8,
        blemished: bool,
    },
    Robot {
        index: u8,
    },
    /// An occluder (worker, cart, overhead crate) scheduled for camera `camera`.
    Occluder {
        camera: u8,
    },
}

/// A scene of at most [`MAX_PRIMS`] primitives and [`MAX_OBJECTS`] objects, on the stack.
#[derive(Debug, Clone)]
pub struct Scene {
    prims: [Prim; MAX_PRIMS],
    n_prims: usize,
    objects: [ObjectKind; MAX_OBJECTS],
    n_objects: usize,
    /// Background colour where nothing is hit.
    pub background: Vec3,
    /// Direction towards the directional light (world, unit).
    pub light_dir: Vec3,
    pub light: f32,
    pub ambient: f32,
}

const EMPTY_PRIM: Prim = Prim {
    shape: Shape::Sphere {
        c: Vec3::ZERO,
        r: 0.0,
    },
    color: Vec3::ZERO,
    texture: Texture::Plain,
    object: 0,
};

impl Default for Scene {
    fn default() -> Self {
        Scene::new()
    }
}

impl Scene {
    pub fn new() -> Self {
        let mut s = Scene {
            prims: [EMPTY_PRIM; MAX_PRIMS],
            n_prims: 0,
            objects: [ObjectKind::Static; MAX_OBJECTS],
            n_objects: 1,
            background: v3(0.6, 0.65, 0.7),
            light_dir: v3(0.3, 0.4, 0.87).normalize(),
            light: 0.75,
            ambient: 0.35,
        };
        s.objects[0] = ObjectKind::Static;
        s
    }

    /// Registers an object and returns its id (object 0 is the static world). When the table
    /// is full, further objects share the static id (they render, unlabelled).
    pub fn object(&mut self, kind: ObjectKind) -> u8 {
        if self.n_objects >= MAX_OBJECTS {
            return 0;
        }
        self.objects[self.n_objects] = kind;
        self.n_objects += 1;
        (self.n_objects - 1) as u8
    }

    /// Adds a primitive; silently ignored beyond [`MAX_PRIMS`] (scenes are built by this crate
    /// and stay far below it; a test pins the largest scene).
    pub fn push(&mut self, shape: Shape, color: Vec3, texture: Texture, object: u8) {
        if self.n_prims < MAX_PRIMS {
            self.prims[self.n_prims] = Prim {
                shape,
                color,
                texture,
                object,
            };
            self.n_prims += 1;
        }
    }

    pub fn sphere(&mut self, c: Vec3, r: f32, color: Vec3, object: u8) {
        self.push(Shape::Sphere { c, r }, color, Texture::Plain, object);
    }

    pub fn capsule(&mut self, a: Vec3, b: Vec3, r: f32, color: Vec3, object: u8) {
        self.push(Shape::Capsule { a, b, r }, color, Texture::Plain, object);
    }

    /// Axis-aligned box from its min and max corners.
    pub fn aabb(&mut self, lo: Vec3, hi: Vec3, color: Vec3, object: u8) {
        self.push(
            Shape::Box {
                c: (lo + hi) * 0.5,
                half: (hi - lo) * 0.5,
                rot: Mat3::IDENTITY,
            },
            color,
            Texture::Plain,
            object,
        );
    }

    pub fn prims(&self) -> &[Prim] {
        &self.prims[..self.n_prims]
    }

    pub fn objects(&self) -> &[ObjectKind] {
        &self.objects[..self.n_objects]
    }
}

/// A pinhole camera: pose `world_from_cam` (OpenCV axes: x right, y down, z forward),
/// intrinsics in pixels, resolution and exposure.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub position: Vec3,
    /// world_from_cam rotation: columns are the camera axes in world coordinates.
    pub rot: Mat3,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
    /// Brightness multiplier (1 = nominal).
    pub exposure: f32,
    /// Depth beyond this is no return (0).
    pub max_range_m: f32,
}

impl Camera {
    /// A camera at `position` looking at `target` with horizontal field of view `hfov_deg`.
    pub fn look_at(position: Vec3, target: Vec3, hfov_deg: f32, width: u32, height: u32) -> Self {
        let z = (target - position).normalize();
        let up = if z.z.abs() > 0.99 {
            v3(0.0, 1.0, 0.0)
        } else {
            Vec3::Z
        };
        let x = z.cross(up).normalize();
        let y = z.cross(x);
        let fx = width as f32 * 0.5 / (hfov_deg.to_radians() * 0.5).tan();
        Camera {
            position,
            rot: Mat3::from_cols(x, y, z),
            fx,
            fy: fx,
            cx: width as f32 * 0.5,
            cy: height as f32 * 0.5,
            width,
            height,
            exposure: 1.0,
            max_range_m: 10.0,
        }
    }

    /// World point to camera coordinates.
    #[inline]
    pub fn to_cam(&self, p: Vec3) -> Vec3 {
        self.rot.transpose().mul_vec(p - self.position)
    }

    /// Pixel coordinates and z-depth of a world point, `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let c = self.to_cam(p);
        (c.z > NEAR_M).then(|| {
            (
                self.fx * c.x / c.z + self.cx,
                self.fy * c.y / c.z + self.cy,
                c.z,
            )
        })
    }

    /// Whether a world point projects inside the image, in front of the camera.
    pub fn in_view(&self, p: Vec3) -> bool {
        self.project(p).is_some_and(|(u, v, _)| {
            u >= 0.0 && v >= 0.0 && u < self.width as f32 && v < self.height as f32
        })
    }
}

/// Per-frame image formation parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOpts {
    /// Gaussian RGB noise, standard deviation in 8-bit levels.
    pub rgb_noise_sigma: f32,
    /// Extra gain on top of the camera's exposure (overexposure degradation > 1).
    pub gain: f32,
    /// Depth noise growing with range (structured-light like); off gives exact depth.
    pub depth_noise: bool,
    /// Probability of a random depth hole per pixel.
    pub hole_rate: f32,
    /// Probability of a hole on the far side of a depth discontinuity (> 10 cm and > 5 %).
    pub edge_hole_rate: f32,
    pub depth_units_per_m: u32,
    /// Key of all per-pixel randomness of this frame (from seed, camera and time).
    pub noise_key: u64,
}

impl Default for RenderOpts {
    fn default() -> Self {
        RenderOpts {
            rgb_noise_sigma: 0.0,
            gain: 1.0,
            depth_noise: false,
            hole_rate: 0.0,
            edge_hole_rate: 0.0,
            depth_units_per_m: 1000,
            noise_key: 0,
        }
    }
}

/// Per-object pixel statistics from a labelled render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ObjectStats {
    /// Pixels where the object is the nearest surface.
    pub visible_px: u32,
    /// Pixels whose ray hits the object at all (visible or hidden behind something).
    pub covered_px: u32,
    /// Bounds of the visible pixels: x0, y0 inclusive, x1, y1 exclusive.
    pub bbox: [u32; 4],
    /// Visible blemish pixels (onions only).
    pub blemish_px: u32,
}

/// Output of a labelled render: statistics per scene object.
#[derive(Debug, Clone)]
pub struct LabelStats {
    pub objects: Vec<(ObjectKind, ObjectStats)>,
}

#[derive(Debug, Clone, Copy)]
struct Prepared {
    kind: u8,
    a: Vec3,
    b: Vec3,
    r: f32,
    k0: f32,
    k1: f32,
    k2: f32,
    m: Mat3,
    rect: [i32; 4],
    /// Nearest possible z-depth of a hit (0 for planes).
    zmin: f32,
    src: usize,
}

const P_SPHERE: u8 = 0;
const P_BOX: u8 = 1;
const P_CAPSULE: u8 = 2;
const P_PLANE: u8 = 3;

const EMPTY_PREP: Prepared = Prepared {
    kind: P_SPHERE,
    a: Vec3::ZERO,
    b: Vec3::ZERO,
    r: 0.0,
    k0: 0.0,
    k1: 0.0,
    k2: 0.0,
    m: Mat3::IDENTITY,
    rect: [0; 4],
    zmin: 0.0,
    src: 0,
};

fn project_rect(cam: &Camera, pts: &[Vec3]) -> Option<[i32; 4]> {
    let (w, h) = (cam.width as i32, cam.height as i32);
    let mut zmax = f32::MIN;
    let mut zmin = f32::MAX;
    for p in pts {
        zmax = zmax.max(p.z);
        zmin = zmin.min(p.z);
    }
    if zmax <= NEAR_M || zmin > cam.max_range_m * 2.0 {
        return None;
    }
    if zmin <= NEAR_M {
        return Some([0, 0, w, h]);
    }
    let (mut u0, mut v0, mut u1, mut v1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in pts {
        let u = cam.fx * p.x / p.z + cam.cx;
        let v = cam.fy * p.y / p.z + cam.cy;
        u0 = u0.min(u);
        v0 = v0.min(v);
        u1 = u1.max(u);
        v1 = v1.max(v);
    }
    let r = [
        (u0.floor() as i32 - 1).clamp(0, w),
        (v0.floor() as i32 - 1).clamp(0, h),
        (u1.ceil() as i32 + 1).clamp(0, w),
        (v1.ceil() as i32 + 1).clamp(0, h),
    ];
    (r[0] < r[2] && r[1] < r[3]).then_some(r)
}

fn aabb_corners(lo: Vec3, hi: Vec3) -> [Vec3; 8] {
    let mut out = [Vec3::ZERO; 8];
    for (i, o) in out.iter_mut().enumerate() {
        *o = v3(
            if i & 1 == 0 { lo.x } else { hi.x },
            if i & 2 == 0 { lo.y } else { hi.y },
            if i & 4 == 0 { lo.z } else { hi.z },
        );
    }
    out
}

/// Transforms the scene into camera space and computes screen bounds.
fn prepare(scene: &Scene, cam: &Camera, out: &mut [Prepared; MAX_PRIMS]) -> usize {
    let cam_from_world = cam.rot.transpose();
    let mut n = 0;
    for (src, p) in scene.prims().iter().enumerate() {
        let mut q = EMPTY_PREP;
        q.src = src;
        let rect = match p.shape {
            Shape::Sphere { c, r } => {
                let c = cam.to_cam(c);
                q.kind = P_SPHERE;
                q.a = c;
                q.r = r;
                q.k0 = c.dot(c) - r * r;
                q.zmin = c.z - r;
                let rv = v3(r, r, r);
                project_rect(cam, &aabb_corners(c - rv, c + rv))
            }
            Shape::Capsule { a, b, r } => {
                let a = cam.to_cam(a);
                let b = cam.to_cam(b);
                q.kind = P_CAPSULE;
                q.a = a;
                q.b = b;
                q.r = r;
                let ba = b - a;
                let oa = -a;
                q.k0 = ba.dot(ba);
                q.k1 = ba.dot(oa);
                q.k2 = oa.dot(oa);
                q.zmin = a.z.min(b.z) - r;
                let rv = v3(r, r, r);
                project_rect(cam, &aabb_corners(a.min(b) - rv, a.max(b) + rv))
            }
            Shape::Box { c, half, rot } => {
                let cc = cam.to_cam(c);
                let cam_from_local = cam_from_world.mul_mat(&rot);
                let local_from_cam = cam_from_local.transpose();
                q.kind = P_BOX;
                q.m = local_from_cam;
                q.a = -local_from_cam.mul_vec(cc);
                q.b = half;
                q.k0 = cc.x;
                q.k1 = cc.y;
                q.k2 = cc.z;
                let corners = aabb_corners(-half, half).map(|l| cc + cam_from_local.mul_vec(l));
                q.zmin = corners.iter().fold(f32::MAX, |m, p| m.min(p.z));
                project_rect(cam, &corners)
            }
            Shape::Plane { p, n } => {
                let nc = cam_from_world.mul_vec(n);
                let pc = cam.to_cam(p);
                q.kind = P_PLANE;
                q.a = nc;
                q.k0 = nc.dot(pc);
                Some([0, 0, cam.width as i32, cam.height as i32])
            }
        };
        if let Texture::Onion { rot, .. } = p.texture {
            // onion_from_cam, for the skin pattern and the blemish.
            q.m = rot.transpose().mul_mat(&cam.rot);
        }
        if let Some(rect) = rect {
            q.rect = rect;
            out[n] = q;
            n += 1;
        }
    }
    // Front to back, planes last: a pixel skips primitives that cannot beat its nearest hit.
    out[..n].sort_unstable_by(|a, b| {
        let key = |q: &Prepared| if q.kind == P_PLANE { f32::MAX } else { q.zmin };
        key(a).total_cmp(&key(b)).then(a.src.cmp(&b.src))
    });
    n
}

#[inline(always)]
fn intersect(q: &Prepared, d: Vec3, dd: f32) -> Option<f32> {
    match q.kind {
        P_SPHERE => {
            let b = d.dot(q.a);
            let disc = b * b - dd * q.k0;
            if disc < 0.0 {
                return None;
            }
            let t = (b - disc.sqrt()) / dd;
            (t > NEAR_M).then_some(t)
        }
        P_BOX => {
            let dl = q.m.mul_vec(d);
            let o = q.a;
            let h = q.b;
            let mut tmin = NEAR_M;
            let mut tmax = f32::MAX;
            for (oi, di, hi) in [(o.x, dl.x, h.x), (o.y, dl.y, h.y), (o.z, dl.z, h.z)] {
                let inv = 1.0 / di;
                let t1 = (-hi - oi) * inv;
                let t2 = (hi - oi) * inv;
                tmin = tmin.max(t1.min(t2));
                tmax = tmax.min(t1.max(t2));
            }
            (tmax >= tmin && tmin > NEAR_M).then_some(tmin)
        }
        P_CAPSULE => {
            let (baba, baoa, oaoa) = (q.k0, q.k1, q.k2);
            let ba = q.b - q.a;
            let oa = -q.a;
            let bard = ba.dot(d);
            let rdoa = d.dot(oa);
            let r2 = q.r * q.r;
            let a = baba * dd - bard * bard;
            let b = baba * rdoa - baoa * bard;
            let c = baba * oaoa - baoa * baoa - r2 * baba;
            let h = b * b - a * c;
            if h < 0.0 {
                return None;
            }
            let t = (-b - h.sqrt()) / a;
            let y = baoa + t * bard;
            if y > 0.0 && y < baba && t > NEAR_M {
                return Some(t);
            }
            let oc = if y <= 0.0 { oa } else { -q.b };
            let bc = d.dot(oc);
            let cc = oc.dot(oc) - r2;
            let hc = bc * bc - dd * cc;
            if hc <= 0.0 {
                return None;
            }
            let t = (-bc - hc.sqrt()) / dd;
            (t > NEAR_M).then_some(t)
        }
        _ => {
            let denom = q.a.dot(d);
            if denom.abs() < 1e-9 {
                return None;
            }
            let t = q.k0 / denom;
            (t > NEAR_M).then_some(t)
        }
    }
}

#[inline]
fn normal_at(q: &Prepared, p: Vec3) -> Vec3 {
    match q.kind {
        P_SPHERE => (p - q.a) * (1.0 / q.r),
        P_CAPSULE => {
            let ba = q.b - q.a;
            let h = ((p - q.a).dot(ba) / q.k0).clamp(0.0, 1.0);
            (p - (q.a + ba * h)).normalize()
        }
        P_BOX => {
            let l = q.m.mul_vec(p) + q.a;
            let r = v3(l.x / q.b.x, l.y / q.b.y, l.z / q.b.z);
            let (ax, ay, az) = (r.x.abs(), r.y.abs(), r.z.abs());
            let nl = if ax >= ay && ax >= az {
                v3(r.x.signum(), 0.0, 0.0)
            } else if ay >= az {
                v3(0.0, r.y.signum(), 0.0)
            } else {
                v3(0.0, 0.0, r.z.signum())
            };
            q.m.transpose().mul_vec(nl)
        }
        _ => q.a,
    }
}

#[inline]
fn onion_pattern(nl: Vec3, blemish_dir: Vec3, blemish_cos: f32, blemished: bool) -> (f32, bool) {
    // Meridian lines: cheap periodic function of the longitude direction.
    let lon = nl.y.atan2(nl.x);
    let mut shade = 1.0 + 0.08 * (lon * 9.0).cos();
    if nl.z.abs() > 0.9 {
        shade *= 0.75; // root and neck
    }
    if blemished {
        let wobble = 0.06 * (lon * 5.0).sin() + 0.04 * (nl.z * 11.0).cos();
        if nl.dot(blemish_dir) > blemish_cos + wobble {
            return (0.0, true);
        }
    }
    (shade, false)
}

/// Renders `scene` from `cam` into `frame` (resized to the camera resolution if needed).
pub fn render(scene: &Scene, cam: &Camera, opts: &RenderOpts, frame: &mut RgbdFrame) {
    render_impl::<false>(scene, cam, opts, frame, &mut []);
}

/// Renders and collects per-object pixel statistics (boxes, visibility, blemish pixels).
pub fn render_labelled(
    scene: &Scene,
    cam: &Camera,
    opts: &RenderOpts,
    frame: &mut RgbdFrame,
) -> LabelStats {
    let mut stats = [ObjectStats {
        bbox: [u32::MAX, u32::MAX, 0, 0],
        ..ObjectStats::default()
    }; MAX_OBJECTS];
    render_impl::<true>(scene, cam, opts, frame, &mut stats);
    let objects = scene
        .objects()
        .iter()
        .zip(stats.iter())
        .map(|(k, s)| {
            let mut s = *s;
            if s.visible_px == 0 {
                s.bbox = [0; 4];
            }
            (*k, s)
        })
        .collect();
    LabelStats { objects }
}

/// Nearest surface along the ray through pixel (u, v): object id and z-depth in metres.
pub fn pick(scene: &Scene, cam: &Camera, u: f32, v: f32) -> Option<(u8, f32)> {
    let mut prep = [EMPTY_PREP; MAX_PRIMS];
    let n = prepare(scene, cam, &mut prep);
    let d = v3((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0);
    let dd = d.dot(d);
    let mut best: Option<(usize, f32)> = None;
    for q in &prep[..n] {
        if let Some(t) = intersect(q, d, dd)
            && best.is_none_or(|(_, bt)| t < bt)
        {
            best = Some((q.src, t));
        }
    }
    best.map(|(src, t)| (scene.prims[src].object, t))
}

fn render_impl<const LABELS: bool>(
    scene: &Scene,
    cam: &Camera,
    opts: &RenderOpts,
    frame: &mut RgbdFrame,
    stats: &mut [ObjectStats],
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    frame.ensure_size(cam.width, cam.height);
    frame.depth_units_per_m = opts.depth_units_per_m;
    let mut prep = [EMPTY_PREP; MAX_PRIMS];
    let n = prepare(scene, cam, &mut prep);
    let light_c = cam.rot.transpose().mul_vec(scene.light_dir);
    let exposure = cam.exposure * opts.gain;
    let units = opts.depth_units_per_m as f32;
    let max_units = (cam.max_range_m * units).min(65_535.0);
    let inv_fx = 1.0 / cam.fx;
    let inv_fy = 1.0 / cam.fy;
    let bg = scene.background * exposure;
    // One mix per pixel and stream: the per-frame keys already hash (seed, camera, time).
    let key_rgb = rng::hash(&[opts.noise_key, rng::stream::PIXEL_NOISE]);
    let key_depth = rng::hash(&[opts.noise_key, rng::stream::DEPTH_NOISE]);
    let mut cand = [0u8; MAX_PRIMS];
    for ty in (0..h).step_by(TILE) {
        for tx in (0..w).step_by(TILE) {
            let (tx1, ty1) = ((tx + TILE).min(w) as i32, (ty + TILE).min(h) as i32);
            let mut nc = 0;
            for (i, q) in prep[..n].iter().enumerate() {
                let r = q.rect;
                if r[0] < tx1 && r[2] > tx as i32 && r[1] < ty1 && r[3] > ty as i32 {
                    cand[nc] = i as u8;
                    nc += 1;
                }
            }
            let cands = &cand[..nc];
            for y in ty..ty1 as usize {
                let dy = (y as f32 + 0.5 - cam.cy) * inv_fy;
                for x in tx..tx1 as usize {
                    let d = v3((x as f32 + 0.5 - cam.cx) * inv_fx, dy, 1.0);
                    let dd = d.dot(d);
                    let mut best_t = f32::MAX;
                    let mut best = usize::MAX;
                    let mut covered = 0u64;
                    for &ci in cands {
                        let q = &prep[ci as usize];
                        let (xi, yi) = (x as i32, y as i32);
                        if xi < q.rect[0]
                            || xi >= q.rect[2]
                            || yi < q.rect[1]
                            || yi >= q.rect[3]
                            || (!LABELS && q.zmin >= best_t)
                        {
                            continue;
                        }
                        if let Some(t) = intersect(q, d, dd) {
                            if LABELS {
                                covered |= 1u64 << scene.prims[q.src].object;
                            }
                            if t < best_t {
                                best_t = t;
                                best = ci as usize;
                            }
                        }
                    }
                    let pix = y * w + x;
                    let (mut color, depth) = if best == usize::MAX || best_t > cam.max_range_m * 2.0
                    {
                        (bg, 0.0)
                    } else {
                        let q = &prep[best];
                        let prim = &scene.prims[q.src];
                        let p = d * best_t;
                        let mut nrm = normal_at(q, p);
                        if nrm.dot(d) > 0.0 {
                            nrm = -nrm;
                        }
                        let mut albedo = prim.color;
                        let mut blemish = false;
                        match prim.texture {
                            Texture::Plain => {}
                            Texture::Checker { size, contrast } => {
                                let pw = cam.rot.mul_vec(p) + cam.position;
                                let parity = ((pw.x / size).floor() as i64
                                    + (pw.y / size).floor() as i64)
                                    & 1;
                                albedo = albedo
                                    * if parity == 0 {
                                        1.0 + contrast
                                    } else {
                                        1.0 - contrast
                                    };
                            }
                            Texture::Stripes {
                                axis,
                                period,
                                contrast,
                            } => {
                                let pw = cam.rot.mul_vec(p) + cam.position;
                                let s = pw.dot(axis) / period;
                                if s - s.floor() < 0.5 {
                                    albedo = albedo * (1.0 - contrast);
                                }
                            }
                            Texture::Onion {
                                blemish_dir,
                                blemish_cos,
                                blemished,
                                ..
                            } => {
                                let nl = q.m.mul_vec(nrm);
                                let (shade, b) =
                                    onion_pattern(nl, blemish_dir, blemish_cos, blemished);
                                if b {
                                    albedo = v3(0.16, 0.11, 0.06);
                                    blemish = true;
                                } else {
                                    albedo = albedo * shade;
                                }
                            }
                        }
                        if LABELS {
                            let s = &mut stats[prim.object as usize];
                            s.visible_px += 1;
                            s.blemish_px += u32::from(blemish);
                            s.bbox[0] = s.bbox[0].min(x as u32);
                            s.bbox[1] = s.bbox[1].min(y as u32);
                            s.bbox[2] = s.bbox[2].max(x as u32 + 1);
                            s.bbox[3] = s.bbox[3].max(y as u32 + 1);
                        }
                        let lambert = nrm.dot(light_c).max(0.0);
                        let shade = (scene.ambient + scene.light * lambert) * exposure;
                        (albedo * shade, best_t)
                    };
                    if LABELS {
                        let mut m = covered;
                        while m != 0 {
                            let b = m.trailing_zeros() as usize;
                            stats[b].covered_px += 1;
                            m &= m - 1;
                        }
                    }
                    if opts.rgb_noise_sigma > 0.0 {
                        let k = rng::mix64(key_rgb.wrapping_add(pix as u64));
                        let s = opts.rgb_noise_sigma / 255.0;
                        color = color
                            + v3(
                                rng::normal_f32(k) * s,
                                rng::normal_f32(rng::mix64(k)) * s,
                                rng::normal_f32(rng::mix64(k ^ 0x55)) * s,
                            );
                    }
                    let o = pix * 3;
                    frame.rgb[o] = (color.x * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
                    frame.rgb[o + 1] = (color.y * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
                    frame.rgb[o + 2] = (color.z * 255.0 + 0.5).clamp(0.0, 255.0) as u8;
                    let mut z = depth;
                    if z > 0.0 && opts.depth_noise {
                        let k = rng::mix64(key_depth.wrapping_add(pix as u64));
                        // Axial noise of structured-light sensors (Nguyen et al. 2012).
                        z += rng::normal_f32(k) * (0.0012 + 0.0019 * (z - 0.4) * (z - 0.4));
                    }
                    let du = z * units + 0.5;
                    frame.depth[pix] = if z <= 0.0 || du >= max_units {
                        0
                    } else {
                        du as u16
                    };
                }
            }
        }
    }
    if opts.hole_rate > 0.0 || opts.edge_hole_rate > 0.0 {
        depth_holes(frame, w, h, opts);
    }
}

/// Random holes and holes at depth discontinuities, as structured-light sensors show.
fn depth_holes(frame: &mut RgbdFrame, w: usize, h: usize, opts: &RenderOpts) {
    let units = opts.depth_units_per_m as f32;
    let key = rng::hash(&[opts.noise_key, rng::stream::DEPTH_HOLES]);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = frame.depth[i];
            if d == 0 {
                continue;
            }
            let r = rng::unit_f32(rng::mix64(key.wrapping_add(i as u64)));
            let mut hole = r < opts.hole_rate;
            if !hole && opts.edge_hole_rate > 0.0 {
                // Neighbours to the right and below are not modified yet.
                let jump = (units * 0.1).max(f32::from(d) * 0.05) as i32;
                let edge = |j: usize| {
                    let e = frame.depth[j];
                    e != 0 && (i32::from(e) - i32::from(d)) < -jump
                };
                let at_edge = (x + 1 < w && edge(i + 1)) || (y + 1 < h && edge(i + w));
                hole = at_edge && r < opts.hole_rate + opts.edge_hole_rate;
            }
            if hole {
                frame.depth[i] = 0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::look_at(v3(0.0, -3.0, 1.0), v3(0.0, 0.0, 1.0), 60.0, 64, 48)
    }

    #[test]
    fn sphere_depth_and_box_are_exact() {
        let mut s = Scene::new();
        let o = s.object(ObjectKind::Hand);
        s.sphere(v3(0.0, 0.0, 1.0), 0.5, v3(1.0, 0.0, 0.0), o);
        let mut f = RgbdFrame::default();
        let stats = render_labelled(&s, &cam(), &RenderOpts::default(), &mut f);
        // The centre pixel ray hits the sphere front at 2.5 m (z-depth; ray nearly axial).
        let d = f.depth_m(32, 24).unwrap();
        assert!((d - 2.5).abs() < 0.01, "{d}");
        assert_eq!(f.depth_m(0, 0), None);
        let hand = stats.objects[1].1;
        assert!(hand.visible_px > 100 && hand.visible_px == hand.covered_px);
        let [x0, y0, x1, y1] = hand.bbox;
        assert!(x0 < 32 && x1 > 32 && y0 < 24 && y1 > 24);
        // Every pixel inside the box with depth belongs to the sphere, every one outside not.
        for y in 0..48 {
            for x in 0..64 {
                let inside = x >= x0 && x < x1 && y >= y0 && y < y1;
                if !inside {
                    assert_eq!(f.depth_m(x, y), None);
                }
            }
        }
    }

    #[test]
    fn occlusion_is_counted() {
        let mut s = Scene::new();
        let back = s.object(ObjectKind::Hand);
        let front = s.object(ObjectKind::Occluder { camera: 0 });
        s.sphere(v3(0.0, 0.0, 1.0), 0.3, v3(1.0, 0.0, 0.0), back);
        s.aabb(
            v3(-1.0, -1.6, 0.0),
            v3(1.0, -1.5, 2.0),
            v3(0.0, 1.0, 0.0),
            front,
        );
        let mut f = RgbdFrame::default();
        let c = cam();
        let stats = render_labelled(&s, &c, &RenderOpts::default(), &mut f);
        assert_eq!(stats.objects[1].1.visible_px, 0);
        assert!(stats.objects[1].1.covered_px > 50);
        let d = f.depth_m(32, 24).unwrap();
        assert!((d - 1.4).abs() < 0.01, "{d}");
        assert_eq!(pick(&s, &c, 32.5, 24.5).map(|p| p.0), Some(front));
    }

    #[test]
    fn capsule_and_plane_hit() {
        let mut s = Scene::new();
        s.capsule(
            v3(-0.5, 0.0, 1.0),
            v3(0.5, 0.0, 1.0),
            0.1,
            v3(1.0, 1.0, 1.0),
            0,
        );
        s.push(
            Shape::Plane {
                p: Vec3::ZERO,
                n: Vec3::Z,
            },
            v3(0.5, 0.5, 0.5),
            Texture::Checker {
                size: 0.5,
                contrast: 0.2,
            },
            0,
        );
        let c = cam();
        let (_, t) = pick(&s, &c, 32.0, 24.0).unwrap();
        assert!((t - 2.9).abs() < 0.02, "{t}");
        // Bottom rows see the floor, top rows the background.
        let mut f = RgbdFrame::default();
        render(&s, &c, &RenderOpts::default(), &mut f);
        assert!(f.depth_m(5, 47).is_some());
        assert!(f.depth_m(5, 0).is_none());
    }
}
