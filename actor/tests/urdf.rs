//! Loading URDFs as common simulators ship them: `package://` meshes in `.stl` and `.obj`, and
//! clear errors for what is missing or malformed.

use std::path::{Path, PathBuf};

use alsac_actor::sim::{PandaEnv, RobotModel, SimError};
use alsac_common::config::TaskConfig;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};

fn shipped() -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf"),
    )
    .expect("shipped URDF")
}

/// A box of half-extents `h` as a binary STL (12 triangles).
fn box_stl(h: f32) -> Vec<u8> {
    let v = |x: f32, y: f32, z: f32| [x * h, y * h, z * h];
    let corners = [
        v(-1., -1., -1.),
        v(1., -1., -1.),
        v(1., 1., -1.),
        v(-1., 1., -1.),
        v(-1., -1., 1.),
        v(1., -1., 1.),
        v(1., 1., 1.),
        v(-1., 1., 1.),
    ];
    let faces = [
        [0, 1, 2],
        [0, 2, 3],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [2, 3, 7],
        [2, 7, 6],
        [1, 2, 6],
        [1, 6, 5],
        [0, 3, 7],
        [0, 7, 4],
    ];
    let mut b = vec![0u8; 80];
    b.extend_from_slice(&(faces.len() as u32).to_le_bytes());
    for f in faces {
        b.extend_from_slice(&[0u8; 12]);
        for i in f {
            for c in corners[i] {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        b.extend_from_slice(&[0u8; 2]);
    }
    b
}

fn box_obj(h: f32) -> String {
    let mut s = String::from("# box\n");
    for x in [-h, h] {
        for y in [-h, h] {
            for z in [-h, h] {
                s.push_str(&format!("v {x} {y} {z}\n"));
            }
        }
    }
    s.push_str("f 1 2 3\n");
    s
}

/// The shipped Panda with every capsule replaced by a `package://` mesh, laid out as
/// `<root>/franka_description/{robots/panda.urdf, meshes/collision/*}`.
fn mesh_panda(root: &Path, skip: Option<&str>) -> PathBuf {
    let pkg = root.join("franka_description");
    std::fs::create_dir_all(pkg.join("robots")).expect("dirs");
    std::fs::create_dir_all(pkg.join("meshes/collision")).expect("dirs");
    let mut text = shipped();
    let mut n = 0;
    while let Some(start) = text.find("<capsule") {
        let end = start + text[start..].find("/>").expect("closed") + 2;
        let (name, bytes): (String, Vec<u8>) = if n % 2 == 0 {
            (format!("part{n}.stl"), box_stl(0.05))
        } else {
            (format!("part{n}.obj"), box_obj(0.05).into_bytes())
        };
        if skip != Some(name.as_str()) {
            std::fs::write(pkg.join("meshes/collision").join(&name), bytes).expect("mesh");
        }
        let mesh =
            format!("<mesh filename=\"package://franka_description/meshes/collision/{name}\"/>");
        text.replace_range(start..end, &mesh);
        n += 1;
    }
    assert!(n >= 10, "every link had a capsule");
    let urdf = pkg.join("robots/panda.urdf");
    std::fs::write(&urdf, text).expect("urdf");
    urdf
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("alsac-urdf-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp");
    dir
}

#[test]
fn a_mesh_based_panda_with_package_paths_loads_and_runs() {
    let dir = temp("mesh");
    let urdf = mesh_panda(&dir, None);
    let model = RobotModel::from_file(&urdf).expect("mesh Panda loads");
    let shapes: usize = model.links.iter().map(|l| l.shapes.len()).sum();
    assert!(shapes >= 10, "every mesh became a collider: {shapes}");
    // Same kinematics as the capsule Panda.
    let capsules = RobotModel::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf"),
    )
    .expect("shipped");
    let q = [0.3, -0.5, 0.2, -2.0, 0.1, 1.8, 0.5];
    let a = model.forward_kinematics(&q).expect("fk");
    let b = capsules.forward_kinematics(&q).expect("fk");
    assert!(a
        .iter()
        .zip(&b)
        .all(|(x, y)| (x.translation - y.translation).length() < 1e-12));
    // And the task runs on it.
    let mut env =
        PandaEnv::new(&TaskConfig::default(), &model, 1, ActorId(0), EnvId(0)).expect("env");
    let mut obs = [0.0; OBS_DIM];
    env.reset(&mut obs);
    for _ in 0..10 {
        env.step([0.2, 0.0, -0.2], &mut obs).expect("steps");
    }
    assert!(obs.iter().all(|v| v.is_finite()));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_mesh_is_an_error_naming_the_file() {
    let dir = temp("missing");
    let urdf = mesh_panda(&dir, Some("part3.obj"));
    let err = RobotModel::from_file(&urdf).expect_err("a missing mesh must not load");
    assert!(matches!(err, SimError::MeshNotFound { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("part3.obj") && msg.contains("panda.urdf"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_urdfs_and_meshes_are_errors_naming_the_problem() {
    let dir = temp("bad");
    let path = dir.join("bad.urdf");
    let err =
        RobotModel::from_str("<robot name=\"x\"><link name=\"a\"/>", &path).expect_err("not XML");
    assert!(err.to_string().contains("bad.urdf"), "{err}");
    let two_roots = "<robot name=\"x\"><link name=\"a\"/><link name=\"b\"/></robot>";
    let err = RobotModel::from_str(two_roots, &path).expect_err("two roots");
    assert!(err.to_string().contains("one root"), "{err}");
    std::fs::write(dir.join("junk.stl"), b"definitely not a mesh").expect("junk");
    let junk = "<robot name=\"x\"><link name=\"a\"><collision><geometry><mesh filename=\"junk.stl\"/></geometry></collision></link></robot>";
    let err = RobotModel::from_str(junk, &path).expect_err("junk mesh");
    assert!(
        matches!(err, SimError::Mesh { .. }) && err.to_string().contains("junk.stl"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
