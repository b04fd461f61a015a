//! A robot description read from URDF: links with inertials and collision shapes, joints with
//! origins, axes and limits. Meshes (`package://`, relative or absolute paths; `.stl` binary or
//! ASCII, `.obj`) are loaded as convex hulls; a mesh that cannot be found or read is an error
//! naming the file and where it was looked for, never a link silently without a collider.

use std::path::{Path, PathBuf};

use parry3d::shape::SharedShape;
use rapier3d::glamx::{DQuat, DVec3, Vec3};
use rapier3d::math::Pose;

use super::SimError;

/// A rigid transform in double precision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Translation, m.
    pub translation: DVec3,
    /// Rotation.
    pub rotation: DQuat,
}

impl Frame {
    /// The identity.
    pub const IDENTITY: Frame = Frame {
        translation: DVec3::ZERO,
        rotation: DQuat::IDENTITY,
    };

    /// From a URDF `<origin xyz rpy>` (rpy: fixed-axis roll, pitch, yaw; R = Rz Ry Rx).
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        let rotation = DQuat::from_rotation_z(rpy[2])
            * DQuat::from_rotation_y(rpy[1])
            * DQuat::from_rotation_x(rpy[0]);
        Self {
            translation: DVec3::from_array(xyz),
            rotation,
        }
    }

    /// `self * other`.
    pub fn then(&self, other: &Frame) -> Frame {
        Frame {
            translation: self.translation + self.rotation * other.translation,
            rotation: (self.rotation * other.rotation).normalize(),
        }
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Frame {
        let r = self.rotation.conjugate();
        Frame {
            translation: -(r * self.translation),
            rotation: r,
        }
    }

    /// Maps a point.
    pub fn point(&self, p: DVec3) -> DVec3 {
        self.translation + self.rotation * p
    }

    /// As a single-precision pose for rapier and parry.
    pub fn to_pose(&self) -> Pose {
        Pose::from_parts(self.translation.as_vec3(), self.rotation.as_quat())
    }
}

/// Mass properties of a link, in the link frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inertial {
    /// Mass, kg.
    pub mass: f64,
    /// Centre of mass.
    pub com: DVec3,
    /// Rotation of the inertia frame (URDF `<inertial><origin rpy>`).
    pub frame: DQuat,
    /// ixx, ixy, ixz, iyy, iyz, izz in that frame, kg m^2.
    pub inertia: [f64; 6],
}

/// One collision shape of a link.
#[derive(Clone)]
pub struct LinkShape {
    /// Where the shape sits in the link frame.
    pub origin: Frame,
    /// The shape.
    pub shape: SharedShape,
}

impl std::fmt::Debug for LinkShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkShape")
            .field("origin", &self.origin)
            .field("shape", &self.shape.shape_type())
            .finish()
    }
}

/// A link.
#[derive(Debug, Clone)]
pub struct LinkModel {
    /// URDF name.
    pub name: String,
    /// Mass properties, if the URDF gives them.
    pub inertial: Option<Inertial>,
    /// Collision shapes.
    pub shapes: Vec<LinkShape>,
}

/// How a joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis, within limits.
    Revolute,
    /// Rotation about the axis, unlimited.
    Continuous,
    /// Translation along the axis (held at its lower limit: fingers closed).
    Prismatic,
    /// No motion.
    Fixed,
}

/// A joint.
#[derive(Debug, Clone)]
pub struct JointModel {
    /// URDF name.
    pub name: String,
    /// Index of the parent link.
    pub parent: usize,
    /// Index of the child link.
    pub child: usize,
    /// Joint frame in the parent link frame.
    pub origin: Frame,
    /// Unit axis in the joint frame.
    pub axis: DVec3,
    /// Kind.
    pub kind: JointKind,
    /// Lower limit, rad or m.
    pub lower: f64,
    /// Upper limit, rad or m.
    pub upper: f64,
    /// Effort limit, N m or N (0 = none given).
    pub effort: f64,
    /// Velocity limit, rad/s or m/s (0 = none given).
    pub velocity: f64,
}

/// A robot: a tree of links and joints with one root.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// Robot name.
    pub name: String,
    /// The file it came from.
    pub source: PathBuf,
    /// Links, in URDF order.
    pub links: Vec<LinkModel>,
    /// Joints, ordered parent before child (depth first from the root).
    pub joints: Vec<JointModel>,
    /// Index of the root link.
    pub root: usize,
}

impl RobotModel {
    /// Reads a URDF file; meshes are resolved relative to it (and `package://` against its
    /// ancestors and `ROS_PACKAGE_PATH`).
    pub fn from_file(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Urdf {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        Self::from_str(&text, path)
    }

    /// Parses URDF text; `path` names it in errors and anchors relative mesh paths.
    pub fn from_str(text: &str, path: &Path) -> Result<Self, SimError> {
        let err = |reason: String| SimError::Urdf {
            path: path.to_path_buf(),
            reason,
        };
        let robot = urdf_rs::read_from_string(text).map_err(|e| err(e.to_string()))?;
        let base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let mut links = Vec::with_capacity(robot.links.len());
        for link in &robot.links {
            let inertial = (link.inertial.mass.value > 0.0).then(|| {
                let i = &link.inertial.inertia;
                let o = &link.inertial.origin;
                let f = Frame::from_xyz_rpy(o.xyz.0, o.rpy.0);
                Inertial {
                    mass: link.inertial.mass.value,
                    com: f.translation,
                    frame: f.rotation,
                    inertia: [i.ixx, i.ixy, i.ixz, i.iyy, i.iyz, i.izz],
                }
            });
            let mut shapes = Vec::new();
            for collision in &link.collision {
                let origin = Frame::from_xyz_rpy(collision.origin.xyz.0, collision.origin.rpy.0);
                let shape = geometry_shape(&collision.geometry, &base_dir, path, &link.name)?;
                shapes.push(LinkShape { origin, shape });
            }
            links.push(LinkModel {
                name: link.name.clone(),
                inertial,
                shapes,
            });
        }
        let index = |name: &str| {
            links
                .iter()
                .position(|l| l.name == name)
                .ok_or_else(|| err(format!("joint refers to unknown link {name:?}")))
        };
        let mut joints = Vec::with_capacity(robot.joints.len());
        for j in &robot.joints {
            let kind = match j.joint_type {
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Continuous => JointKind::Continuous,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                urdf_rs::JointType::Fixed => JointKind::Fixed,
                ref other => {
                    return Err(err(format!(
                        "joint {:?}: type {other:?} is not supported (revolute, continuous, \
                         prismatic and fixed are)",
                        j.name
                    )))
                }
            };
            let axis = DVec3::from_array(j.axis.xyz.0);
            if kind != JointKind::Fixed && (axis.length() <= 1e-9 || !axis.is_finite()) {
                return Err(err(format!("joint {:?} has a zero axis", j.name)));
            }
            joints.push(JointModel {
                name: j.name.clone(),
                parent: index(&j.parent.link)?,
                child: index(&j.child.link)?,
                origin: Frame::from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0),
                axis: if kind == JointKind::Fixed {
                    DVec3::Z
                } else {
                    axis.normalize()
                },
                kind,
                lower: j.limit.lower,
                upper: j.limit.upper,
                effort: j.limit.effort,
                velocity: j.limit.velocity,
            });
        }
        // One root, every other link the child of exactly one joint.
        let mut parent_of = vec![None; links.len()];
        for (ji, j) in joints.iter().enumerate() {
            if parent_of[j.child].replace(ji).is_some() {
                return Err(err(format!(
                    "link {:?} has two parent joints",
                    links[j.child].name
                )));
            }
        }
        let roots: Vec<usize> = (0..links.len())
            .filter(|l| parent_of[*l].is_none())
            .collect();
        let [root] = roots[..] else {
            return Err(err(format!(
                "expected one root link, found {}: {:?}",
                roots.len(),
                roots.iter().map(|r| &links[*r].name).collect::<Vec<_>>()
            )));
        };
        // Depth-first order from the root, so a parent's pose is known before its children's.
        let mut ordered = Vec::with_capacity(joints.len());
        let mut stack = vec![root];
        while let Some(link) = stack.pop() {
            let mut children: Vec<usize> = (0..joints.len())
                .filter(|j| joints[*j].parent == link)
                .collect();
            children.reverse();
            for j in children {
                ordered.push(j);
                stack.push(joints[j].child);
            }
        }
        if ordered.len() != joints.len() {
            return Err(err(
                "the joints do not form a tree (a cycle or a detached part)".into(),
            ));
        }
        let joints = ordered.into_iter().map(|j| joints[j].clone()).collect();
        Ok(Self {
            name: robot.name,
            source: path.to_path_buf(),
            links,
            joints,
            root,
        })
    }

    /// The index of a link by name.
    pub fn link(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    /// Indices (into `joints`) of the joints driven by a configuration vector: the revolute
    /// and continuous ones, in tree order. Prismatic joints (fingers) stay at their lower limit.
    pub fn actuated_joints(&self) -> Vec<usize> {
        (0..self.joints.len())
            .filter(|j| {
                matches!(
                    self.joints[*j].kind,
                    JointKind::Revolute | JointKind::Continuous
                )
            })
            .collect()
    }

    /// World frame of every link for configuration `q` (one value per actuated joint), with
    /// the root at the origin. Errors if `q` has the wrong length.
    pub fn forward_kinematics(&self, q: &[f64]) -> Result<Vec<Frame>, SimError> {
        let actuated = self.actuated_joints();
        if q.len() != actuated.len() {
            return Err(SimError::Configuration {
                expected: actuated.len(),
                found: q.len(),
                robot: self.name.clone(),
            });
        }
        let mut value = vec![0.0; self.joints.len()];
        for (k, j) in actuated.iter().enumerate() {
            value[*j] = q[k];
        }
        let mut frames = vec![Frame::IDENTITY; self.links.len()];
        for (ji, j) in self.joints.iter().enumerate() {
            let motion = match j.kind {
                JointKind::Revolute | JointKind::Continuous => Frame {
                    translation: DVec3::ZERO,
                    rotation: DQuat::from_axis_angle(j.axis, value[ji]),
                },
                JointKind::Prismatic => Frame {
                    translation: j.axis * j.lower,
                    rotation: DQuat::IDENTITY,
                },
                JointKind::Fixed => Frame::IDENTITY,
            };
            frames[j.child] = frames[j.parent].then(&j.origin).then(&motion);
        }
        Ok(frames)
    }
}

fn geometry_shape(
    geometry: &urdf_rs::Geometry,
    base_dir: &Path,
    urdf: &Path,
    link: &str,
) -> Result<SharedShape, SimError> {
    let positive = |what: &str, v: f64| {
        if v > 0.0 && v.is_finite() {
            Ok(v as f32)
        } else {
            Err(SimError::Urdf {
                path: urdf.to_path_buf(),
                reason: format!("link {link:?}: {what} must be positive, got {v}"),
            })
        }
    };
    Ok(match geometry {
        urdf_rs::Geometry::Sphere { radius } => {
            SharedShape::ball(positive("sphere radius", *radius)?)
        }
        urdf_rs::Geometry::Capsule { radius, length } => {
            // URDF capsules lie along z; `length` is the distance between the sphere centres.
            let r = positive("capsule radius", *radius)?;
            let half = (*length as f32 / 2.0).max(0.0);
            SharedShape::capsule(Vec3::new(0.0, 0.0, -half), Vec3::new(0.0, 0.0, half), r)
        }
        urdf_rs::Geometry::Cylinder { radius, length } => SharedShape::cylinder(
            positive("cylinder length", *length)? / 2.0,
            positive("cylinder radius", *radius)?,
        ),
        urdf_rs::Geometry::Box { size } => SharedShape::cuboid(
            positive("box size x", size.0[0])? / 2.0,
            positive("box size y", size.0[1])? / 2.0,
            positive("box size z", size.0[2])? / 2.0,
        ),
        urdf_rs::Geometry::Mesh { filename, scale } => {
            let file = resolve_mesh(filename, base_dir, urdf, link)?;
            let scale = scale.map_or([1.0; 3], |s| s.0);
            let points = super::mesh::load_points(&file).map_err(|reason| SimError::Mesh {
                urdf: urdf.to_path_buf(),
                link: link.to_string(),
                file: file.clone(),
                reason,
            })?;
            let scaled: Vec<Vec3> = points
                .iter()
                .map(|p| {
                    Vec3::new(
                        p[0] * scale[0] as f32,
                        p[1] * scale[1] as f32,
                        p[2] * scale[2] as f32,
                    )
                })
                .collect();
            SharedShape::convex_hull(&scaled).ok_or_else(|| SimError::Mesh {
                urdf: urdf.to_path_buf(),
                link: link.to_string(),
                file: file.clone(),
                reason: format!(
                    "no convex hull of its {} vertices (degenerate mesh)",
                    scaled.len()
                ),
            })?
        }
    })
}

/// Finds a mesh: `package://pkg/rest` is looked for as `<dir>/pkg/rest` for the URDF's folder
/// and each ancestor and each `ROS_PACKAGE_PATH` entry (and as `<dir>/rest` when the URDF lies
/// inside the package itself); `file://` and plain paths are taken relative to the URDF.
pub fn resolve_mesh(
    uri: &str,
    base_dir: &Path,
    urdf: &Path,
    link: &str,
) -> Result<PathBuf, SimError> {
    let not_found = |tried: Vec<PathBuf>| SimError::MeshNotFound {
        urdf: urdf.to_path_buf(),
        link: link.to_string(),
        uri: uri.to_string(),
        tried,
    };
    if let Some(rest) = uri.strip_prefix("package://") {
        let (package, relative) = rest.split_once('/').unwrap_or((rest, ""));
        let mut roots: Vec<PathBuf> = base_dir.ancestors().map(Path::to_path_buf).collect();
        if let Ok(paths) = std::env::var("ROS_PACKAGE_PATH") {
            roots.extend(std::env::split_paths(&paths));
        }
        let mut tried = Vec::new();
        for root in roots {
            let candidates = [
                root.join(package).join(relative),
                // The URDF lives inside the package: <package>/urdf/robot.urdf.
                if root.file_name().is_some_and(|n| n == package) {
                    root.join(relative)
                } else {
                    PathBuf::new()
                },
            ];
            for c in candidates {
                if c.as_os_str().is_empty() {
                    continue;
                }
                if c.is_file() {
                    return Ok(c);
                }
                tried.push(c);
            }
        }
        return Err(not_found(tried));
    }
    let path = uri.strip_prefix("file://").unwrap_or(uri);
    let path = Path::new(path);
    let full = if path.is_absolute() {
        path.to_path_buf()
    } else {
        base_dir.join(path)
    };
    if full.is_file() {
        Ok(full)
    } else {
        Err(not_found(vec![full]))
    }
}

/// Quaternion of single precision from a frame (helper for tests and tools).
pub fn quat_xyzw(f: &Frame) -> [f64; 4] {
    let q: DQuat = f.rotation;
    [q.x, q.y, q.z, q.w]
}
