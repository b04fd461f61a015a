//! The Panda tracking environment: the only code that names rapier, parry and urdf-rs.
//!
//! - [`model`]: a robot read from URDF (primitives, or `.stl`/`.obj` meshes via `package://`).
//! - [`arm`]: the arm as a rapier multibody with motors, IK and parry distance queries.
//! - [`ik`]: damped-least-squares IK with joint limits and a null-space posture.
//! - [`mod@env`]: the task (SPEC.md section 2): scene, observation, reward, metrics; [`env::VecEnv`].
//! - [`baselines`]: random, scripted, potential-field and oracle policies.
//! - [`reward`]: the reward of one step from the distances (the presets' terms).
//! - [`fields`]: steering and the potential field's push, for the baselines and the residual
//!   policies of `env.base_action`.

pub mod arm;
pub mod baselines;
pub mod env;
pub mod fields;
pub mod ik;
pub mod mesh;
pub mod model;
pub mod reward;

use std::path::PathBuf;

pub use env::{PandaEnv, StepOutcome, VecEnv};
pub use model::RobotModel;

/// Why the environment failed; every variant names the file, link, env or step.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The URDF could not be read or parsed.
    #[error("URDF {path}: {reason}")]
    Urdf {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A mesh named by the URDF does not exist.
    #[error("URDF {urdf}: link {link:?}: mesh {uri:?} not found (looked at {tried:?})")]
    MeshNotFound {
        /// The URDF.
        urdf: PathBuf,
        /// The link.
        link: String,
        /// The mesh as written in the URDF.
        uri: String,
        /// Where it was looked for.
        tried: Vec<PathBuf>,
    },
    /// A mesh exists but cannot be used.
    #[error("URDF {urdf}: link {link:?}: mesh {file}: {reason}")]
    Mesh {
        /// The URDF.
        urdf: PathBuf,
        /// The link.
        link: String,
        /// The mesh file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The robot cannot be simulated as the task needs.
    #[error("robot {path}: {reason}")]
    Robot {
        /// The URDF.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A configuration vector of the wrong length.
    #[error("robot {robot:?} has {expected} actuated joints, got {found} joint values")]
    Configuration {
        /// The robot.
        robot: String,
        /// Actuated joints.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// An action holds NaN or infinity; the simulation was not touched.
    #[error("actor {actor} env {env} episode {episode} step {step}: non-finite action {action:?}")]
    NonFiniteAction {
        /// The actor.
        actor: u32,
        /// The environment.
        env: u32,
        /// The episode.
        episode: u64,
        /// The step within the episode.
        step: u32,
        /// The action.
        action: [f32; 3],
    },
}
