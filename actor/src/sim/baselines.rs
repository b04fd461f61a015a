//! Policies that do not learn (`alsac eval --policy`, `alsac env rollout --policy`), the lines a trained policy must beat (issue 14): uniform random
//! actions, steering at the target, an artificial potential field, and the oracle, a
//! privileged sampling planner that copies the whole simulator state each step (so it knows
//! where the obstacles will be), tries a few dozen candidate actions over a short horizon and
//! applies the best. The oracle is no deployable policy: it shows what this action interface
//! allows in this scene. Every baseline acts through the same 3-D action and the same IK as a
//! trained policy.

use alsac_common::rng::Rng;
use alsac_common::wire::{ACTION_DIM, OBS_DIM};
use rapier3d::glamx::Vec3;

use super::env::{EnvState, PandaEnv};
use super::fields::{self, clip};
use super::model::RobotModel;
use super::SimError;

/// Which baseline, with its knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Baseline {
    /// Uniform actions in [-1, 1]^3.
    Random,
    /// Steer straight at where the target will be after this control period.
    Scripted,
    /// Attraction to the target plus repulsion from the obstacles (see [`Apf`]).
    Apf(Apf),
    /// The privileged sampling planner (see [`OracleOptions`]).
    Oracle(OracleOptions),
}

impl Baseline {
    /// The name in `--policy` and in reports.
    pub fn name(&self) -> String {
        match self {
            Baseline::Random => "random".into(),
            Baseline::Scripted => "scripted".into(),
            Baseline::Apf(a) => format!("apf(gain={})", a.repulsion_gain),
            Baseline::Oracle(o) if o.horizon_steps == OracleOptions::default().horizon_steps => {
                format!("oracle(collision_weight={})", o.collision_weight)
            }
            Baseline::Oracle(o) => format!(
                "oracle(collision_weight={}, horizon_steps={})",
                o.collision_weight, o.horizon_steps
            ),
        }
    }

    /// Parses `random`, `scripted`, `apf`, `apf:GAIN`, `oracle`, `oracle:COLLISION_WEIGHT` or
    /// `oracle:COLLISION_WEIGHT:HORIZON_STEPS` (1 to [`MAX_ORACLE_HORIZON`] steps).
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "random" => Some(Baseline::Random),
            "scripted" | "steer" => Some(Baseline::Scripted),
            "apf" => Some(Baseline::Apf(Apf::default())),
            "oracle" => Some(Baseline::Oracle(OracleOptions::default())),
            _ => {
                if let Some(rest) = text.strip_prefix("oracle:") {
                    let (w, horizon) = match rest.split_once(':') {
                        Some((w, h)) => (w, h.parse::<u32>().ok()?),
                        None => (rest, OracleOptions::default().horizon_steps),
                    };
                    let w = w.parse::<f32>().ok()?;
                    let valid =
                        w.is_finite() && w >= 0.0 && (1..=MAX_ORACLE_HORIZON).contains(&horizon);
                    return valid.then_some(Baseline::Oracle(OracleOptions {
                        collision_weight: w,
                        horizon_steps: horizon,
                    }));
                }
                let gain = text.strip_prefix("apf:")?.parse::<f32>().ok()?;
                (gain.is_finite() && gain >= 0.0).then_some(Baseline::Apf(Apf {
                    repulsion_gain: gain,
                    ..Apf::default()
                }))
            }
        }
    }
}

/// The artificial potential field: the steering action plus, for each control point on the
/// arm (the tool centre point and the origins of the forearm and wrist bodies) within
/// `influence_m` of an obstacle's surface, a push away from that obstacle's centre that grows
/// linearly from 0 at `influence_m` to `repulsion_gain` at contact. The sum is clipped to the
/// action box. Pushing the hand away also moves the links behind it, which is all a 3-D
/// end-effector action can do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Apf {
    /// Action units at contact. Default 1.
    pub repulsion_gain: f32,
    /// Distance from an obstacle's surface where the push starts, m. Default 0.15.
    pub influence_m: f32,
}

impl Default for Apf {
    fn default() -> Self {
        Self {
            repulsion_gain: 1.0,
            influence_m: fields::INFLUENCE_M,
        }
    }
}

/// The longest look-ahead `oracle:W:H` accepts: one episode (100 steps).
pub const MAX_ORACLE_HORIZON: u32 = 100;

/// The oracle's search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OracleOptions {
    /// Steps each candidate is simulated ahead. Default 5 (0.21 s).
    pub horizon_steps: u32,
    /// Weight of a collision step against a goal step in the score. Default 1 (the metrics'
    /// own balance: one point of success against one point of safety).
    pub collision_weight: f32,
}

impl Default for OracleOptions {
    fn default() -> Self {
        Self {
            horizon_steps: 5,
            collision_weight: 1.0,
        }
    }
}

/// Steering at where the target will be after one control period.
fn steer(env: &PandaEnv) -> Vec3 {
    let (target, _) = env.scene();
    fields::steer(
        env.config(),
        env.arm().tcp_pose().translation,
        target,
        env.target_velocity(),
    )
}

/// Each of the oracle's candidates: its first action (clipped) and its score.
pub type OracleScores = Vec<([f32; ACTION_DIM], f32)>;

/// A baseline bound to its state (random generator, planner env).
pub struct Controller {
    kind: Baseline,
    state: ControllerState,
}

enum ControllerState {
    Random(Rng),
    Scripted,
    Apf(Apf),
    Oracle(Box<Planner>, OracleOptions),
}

struct Planner {
    env: PandaEnv,
    saved: EnvState,
    candidates: Vec<Candidate>,
}

/// One candidate of the oracle: a first action, then either the same again or steering.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    first: Vec3,
    then_steer: bool,
}

impl Controller {
    /// `kind` for envs of `env`'s config and `model`, seeded with `seed` (random only).
    pub fn new(
        kind: Baseline,
        env: &PandaEnv,
        model: &RobotModel,
        seed: u64,
    ) -> Result<Self, SimError> {
        let state = match kind {
            Baseline::Random => ControllerState::Random(Rng::new(seed ^ 0x6261_7365)),
            Baseline::Scripted => ControllerState::Scripted,
            Baseline::Apf(a) => ControllerState::Apf(a),
            Baseline::Oracle(o) => {
                let planner_env = PandaEnv::new(
                    env.config(),
                    model,
                    seed,
                    alsac_common::wire::ActorId(0),
                    alsac_common::wire::EnvId(0),
                )?;
                // The 27 points of {-1, 0, 1}^3 (full speed along every axis and diagonal, and
                // standing still), each held over the horizon or taken once and followed by
                // steering.
                let mut candidates = Vec::new();
                for x in [-1.0f32, 0.0, 1.0] {
                    for y in [-1.0f32, 0.0, 1.0] {
                        for z in [-1.0f32, 0.0, 1.0] {
                            for then_steer in [false, true] {
                                candidates.push(Candidate {
                                    first: Vec3::new(x, y, z),
                                    then_steer,
                                });
                            }
                        }
                    }
                }
                let planner = Planner {
                    env: planner_env,
                    saved: EnvState::default(),
                    candidates,
                };
                ControllerState::Oracle(Box::new(planner), o)
            }
        };
        Ok(Self { kind, state })
    }

    /// The baseline's kind.
    pub fn kind(&self) -> Baseline {
        self.kind
    }

    /// The action for `env` now.
    pub fn act(&mut self, env: &PandaEnv) -> Result<[f32; ACTION_DIM], SimError> {
        Ok(match &mut self.state {
            ControllerState::Random(rng) => [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0),
            ControllerState::Scripted => clip(steer(env)),
            ControllerState::Apf(apf) => clip(steer(env) + repulsion(env, apf)),
            ControllerState::Oracle(planner, o) => planner.best(env, o)?,
        })
    }

    /// The oracle's every candidate from `env`'s state: its first action and its score (the
    /// action `act` returns is the first one with the highest score). `None` for the other
    /// baselines, which score nothing. For research tools that ask how close the oracle's
    /// decisions are.
    pub fn oracle_scores(&mut self, env: &PandaEnv) -> Result<Option<OracleScores>, SimError> {
        match &mut self.state {
            ControllerState::Oracle(planner, o) => {
                let mut out = Vec::with_capacity(planner.candidates.len() + 1);
                planner.score_all(env, o, |a, s| out.push((a, s)))?;
                Ok(Some(out))
            }
            _ => Ok(None),
        }
    }
}

/// The potential field's push, in action units.
fn repulsion(env: &PandaEnv, apf: &Apf) -> Vec3 {
    let (_, obstacles) = env.scene();
    fields::repulsion(
        env.arm(),
        obstacles.iter().map(|o| (o.position, o.radius)),
        apf.repulsion_gain,
        apf.influence_m,
    )
}

impl Planner {
    /// Tries every candidate from `env`'s state and returns the first action of the best.
    fn best(&mut self, env: &PandaEnv, o: &OracleOptions) -> Result<[f32; ACTION_DIM], SimError> {
        let mut best = (f32::NEG_INFINITY, clip(steer(env)));
        self.score_all(env, o, |a, score| {
            if score > best.0 {
                best = (score, a);
            }
        })?;
        Ok(best.1)
    }

    /// Simulates every candidate from `env`'s state and hands each first action (clipped) and
    /// score to `seen`, steering first.
    fn score_all(
        &mut self,
        env: &PandaEnv,
        o: &OracleOptions,
        mut seen: impl FnMut([f32; ACTION_DIM], f32),
    ) -> Result<(), SimError> {
        env.save_state(&mut self.saved);
        let steer_now = steer(env);
        let delta = env.config().delta_m();
        let collision_m = env.config().collision_distance_m;
        let mut obs = [0.0f32; OBS_DIM];
        let steer_first = Candidate {
            first: steer_now,
            then_steer: true,
        };
        for c in std::iter::once(steer_first).chain(self.candidates.iter().copied()) {
            self.env.restore_state(&self.saved);
            let mut score = 0.0f32;
            let mut discount = 1.0f32;
            for h in 0..o.horizon_steps {
                let a = if h == 0 || !c.then_steer {
                    c.first
                } else {
                    steer(&self.env)
                };
                let out = self.env.step(clip(a), &mut obs)?;
                let goal = f32::from(u8::from(out.distance_to_target_m < delta));
                let hit = f32::from(u8::from(out.distance_to_obstacles_m < collision_m));
                // The metrics themselves, with a small pull towards the target and away from
                // the obstacles to break ties between candidates that score alike.
                score += discount
                    * (goal - o.collision_weight * hit - 0.1 * out.distance_to_target_m
                        + 0.1 * out.distance_to_obstacles_m.min(0.1));
                discount *= 0.9;
                if out.done() {
                    break;
                }
            }
            seen(clip(c.first), score);
        }
        Ok(())
    }
}
