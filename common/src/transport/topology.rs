//! Every service of a run, with its messaging pattern and capacities, derived from the config.
//!
//! This is the one place where queue depths and port counts are decided. The rules:
//! transitions and everything else a learner must not lose use safe overflow OFF and a
//! blocking publisher (backpressure, never a silent drop); weights and stats use history 1 and
//! safe overflow ON ("latest wins"). Publisher slots are sized for the actors plus spares, so a
//! restarted actor finds a slot even before its dead predecessor is cleaned up.

use crate::config::RunConfig;

/// The messaging pattern of a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    /// Many-to-many publish/subscribe.
    PublishSubscribe,
    /// Request/response (client asks, server answers).
    RequestResponse,
}

/// What a publisher does when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overflow {
    /// The publisher waits until the subscriber takes a sample (nothing is lost).
    Block,
    /// The oldest sample is replaced ("latest wins").
    ReplaceOldest,
}

/// One service: its short name and capacities.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceSpec {
    /// Short name; the full service name is `alsac/<run id>/<name>`.
    pub name: &'static str,
    /// Messaging pattern.
    pub pattern: Pattern,
    /// Publishers (or clients) at most.
    pub max_publishers: usize,
    /// Subscribers (or servers) at most.
    pub max_subscribers: usize,
    /// Samples each subscriber buffers (responses per pending request for request/response).
    pub subscriber_buffer: usize,
    /// Samples kept for late joiners.
    pub history: usize,
    /// What happens on a full buffer.
    pub overflow: Overflow,
    /// Nodes (processes) that may open the service.
    pub max_nodes: usize,
    /// Initial slice length in elements (slices grow as needed; 0 for fixed-size payloads).
    pub initial_slice_len: usize,
    /// A publisher retries until at least one subscriber holds the message, so nothing is lost
    /// before the subscriber connects; false for messages nobody may be listening to.
    pub require_subscriber: bool,
}

/// All services of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topology {
    /// `[Transition]` batches, actors -> replay.
    pub transitions: ServiceSpec,
    /// Episode summaries, actors -> launcher.
    pub episodes: ServiceSpec,
    /// Policy weights (safetensors bytes), learner -> actors.
    pub weights: ServiceSpec,
    /// Sample requests and batches, learner <-> replay.
    pub samples: ServiceSpec,
    /// Priority updates, learner -> replay.
    pub priorities: ServiceSpec,
    /// Replay statistics, replay -> launcher.
    pub replay_stats: ServiceSpec,
    /// Learner statistics, learner -> launcher.
    pub learner_stats: ServiceSpec,
    /// PPO's rollout segments, actors -> learner (blocking, no drops).
    pub rollouts: ServiceSpec,
}

impl Topology {
    /// The services of a run with this config.
    pub fn new(config: &RunConfig) -> Self {
        let t = &config.transport;
        // Remote actors (`[remote]`) publish through the learner host's bridge, one publisher
        // per remote actor id, as local ones do.
        let actors = config.run.actors as usize + config.remote.actors as usize;
        let spares = t.spare_publishers as usize;
        let actor_slots = actors + spares;
        // Every process, plus restarted ones whose dead predecessors are not yet cleaned up,
        // plus tools (bench, eval, tests) that open the services.
        let nodes = actor_slots + 3 * 2 + 8;
        let singleton = 1 + spares;
        Self {
            transitions: ServiceSpec {
                name: "transitions",
                pattern: Pattern::PublishSubscribe,
                max_publishers: actor_slots,
                max_subscribers: singleton,
                subscriber_buffer: t.transitions_buffer as usize,
                history: 0,
                overflow: Overflow::Block,
                max_nodes: nodes,
                initial_slice_len: config.actor.publish_batch_transitions as usize,
                require_subscriber: true,
            },
            episodes: ServiceSpec {
                name: "episodes",
                pattern: Pattern::PublishSubscribe,
                max_publishers: actor_slots,
                max_subscribers: singleton + 2,
                subscriber_buffer: t.episodes_buffer as usize,
                history: 0,
                overflow: Overflow::Block,
                max_nodes: nodes,
                initial_slice_len: 0,
                require_subscriber: false,
            },
            weights: ServiceSpec {
                name: "weights",
                pattern: Pattern::PublishSubscribe,
                max_publishers: singleton,
                max_subscribers: actor_slots + 4,
                subscriber_buffer: 1,
                history: 1,
                overflow: Overflow::ReplaceOldest,
                max_nodes: nodes,
                initial_slice_len: t.weights_initial_bytes as usize,
                require_subscriber: false,
            },
            samples: ServiceSpec {
                name: "samples",
                pattern: Pattern::RequestResponse,
                max_publishers: singleton + 2,
                max_subscribers: singleton,
                subscriber_buffer: 2,
                history: 0,
                overflow: Overflow::Block,
                max_nodes: nodes,
                initial_slice_len: 0,
                require_subscriber: true,
            },
            priorities: ServiceSpec {
                name: "priorities",
                pattern: Pattern::PublishSubscribe,
                max_publishers: singleton + 2,
                max_subscribers: singleton,
                subscriber_buffer: 64,
                history: 0,
                overflow: Overflow::Block,
                max_nodes: nodes,
                initial_slice_len: config.learner.batch_size as usize,
                require_subscriber: true,
            },
            replay_stats: ServiceSpec {
                name: "replay_stats",
                pattern: Pattern::PublishSubscribe,
                max_publishers: singleton,
                max_subscribers: 4,
                subscriber_buffer: 1,
                history: 1,
                overflow: Overflow::ReplaceOldest,
                max_nodes: nodes,
                initial_slice_len: 0,
                require_subscriber: false,
            },
            learner_stats: ServiceSpec {
                name: "learner_stats",
                pattern: Pattern::PublishSubscribe,
                max_publishers: singleton,
                max_subscribers: 4,
                subscriber_buffer: 1,
                history: 1,
                overflow: Overflow::ReplaceOldest,
                max_nodes: nodes,
                initial_slice_len: 0,
                require_subscriber: false,
            },
            rollouts: ServiceSpec {
                name: "rollouts",
                pattern: Pattern::PublishSubscribe,
                max_publishers: actor_slots,
                max_subscribers: singleton,
                // Two rounds of one segment per env: an actor publishes a round while the
                // learner trains on the last, then waits.
                subscriber_buffer: (config.actor.envs_per_actor as usize * 2).max(2),
                history: 0,
                overflow: Overflow::Block,
                max_nodes: nodes,
                initial_slice_len: crate::wire::SegmentLayout {
                    steps: config.ppo.segment_steps as usize,
                    history_len: config.nets.history_len as usize,
                }
                .float_len(),
                require_subscriber: true,
            },
        }
    }

    /// Every service, for listing and cleanup.
    pub fn services(&self) -> [&ServiceSpec; 8] {
        [
            &self.rollouts,
            &self.transitions,
            &self.episodes,
            &self.weights,
            &self.samples,
            &self.priorities,
            &self.replay_stats,
            &self.learner_stats,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capacities_follow_the_config() {
        let mut config = RunConfig::default();
        config.run.actors = 7;
        config.transport.spare_publishers = 3;
        let t = Topology::new(&config);
        assert!(t.transitions.max_publishers >= 7 + 3);
        assert_eq!(t.transitions.overflow, Overflow::Block);
        assert_eq!(t.weights.history, 1);
        assert_eq!(t.weights.overflow, Overflow::ReplaceOldest);
        assert!(t.weights.max_subscribers >= 10);
        assert!(t.rollouts.max_publishers >= 7 + 3);
        assert_eq!(t.rollouts.overflow, Overflow::Block);
        let names: std::collections::HashSet<_> = t.services().iter().map(|s| s.name).collect();
        assert_eq!(names.len(), 8, "service names are unique");
    }
}
