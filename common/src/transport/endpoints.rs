//! The endpoints of every pub/sub service: one typed publisher and subscriber constructor per
//! service on [`Transport`], and their type names. The `samples` client and server are in
//! `samples`.

use super::{
    SlicePublisher, SliceSubscriber, Transport, TransportError, ValuePublisher, ValueSubscriber,
};
use crate::wire::RolloutHeader;
use crate::wire::{
    EpisodeSummary, Header, LearnerStats, MessageKind, PolicyWeightsHeader, PriorityUpdate,
    ReplayStats, SenderId, Transition,
};
use crate::Shutdown;

impl Transport {
    /// Actors publish batches of transitions here.
    pub fn transitions_publisher(
        &self,
        sender: SenderId,
    ) -> Result<TransitionsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.transitions,
            MessageKind::Transitions,
            sender,
            None,
        )
        .map(SlicePublisher)
    }

    /// Like [`Transport::transitions_publisher`], but a send blocked by a full queue (the
    /// replay server's rate limiter holding inserts back) gives up once `stop` is raised and
    /// returns [`TransportError::GaveUp`]; what it held is dropped. Actors use this so that a
    /// stop is never stuck behind the limiter.
    pub fn transitions_publisher_until(
        &self,
        sender: SenderId,
        stop: &Shutdown,
    ) -> Result<TransitionsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.transitions,
            MessageKind::Transitions,
            sender,
            Some(stop.clone()),
        )
        .map(SlicePublisher)
    }

    /// The replay server takes transitions from every actor here.
    pub fn transitions_subscriber(&self) -> Result<TransitionsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.transitions, MessageKind::Transitions)
    }

    /// PPO's actors publish rollout segments here; a send blocked by a full queue gives up
    /// once `stop` is raised, like [`Transport::transitions_publisher_until`].
    pub fn rollouts_publisher(
        &self,
        sender: SenderId,
        stop: &Shutdown,
    ) -> Result<RolloutsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.rollouts,
            MessageKind::RolloutSegment,
            sender,
            Some(stop.clone()),
        )
        .map(SlicePublisher)
    }

    /// PPO's learner takes rollout segments from every actor here.
    pub fn rollouts_subscriber(&self) -> Result<RolloutsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.rollouts, MessageKind::RolloutSegment)
    }

    /// Actors publish a summary at each episode end.
    pub fn episodes_publisher(
        &self,
        sender: SenderId,
    ) -> Result<EpisodesPublisher, TransportError> {
        self.value_outlet(&self.topology.episodes, MessageKind::EpisodeSummary, sender)
            .map(ValuePublisher)
    }

    /// The launcher reads episode summaries here.
    pub fn episodes_subscriber(&self) -> Result<EpisodesSubscriber, TransportError> {
        self.value_inlet(&self.topology.episodes, MessageKind::EpisodeSummary)
    }

    /// The learner broadcasts weights here (latest wins, history 1).
    pub fn weights_publisher(&self) -> Result<WeightsPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.weights,
            MessageKind::PolicyWeights,
            SenderId::LEARNER,
            None,
        )
        .map(SlicePublisher)
    }

    /// Actors pick up the newest weights here.
    pub fn weights_subscriber(&self) -> Result<WeightsSubscriber, TransportError> {
        self.slice_inlet(&self.topology.weights, MessageKind::PolicyWeights)
    }

    /// The learner sends priority updates here.
    pub fn priorities_publisher(&self) -> Result<PrioritiesPublisher, TransportError> {
        self.slice_outlet(
            &self.topology.priorities,
            MessageKind::PriorityUpdates,
            SenderId::LEARNER,
            None,
        )
        .map(SlicePublisher)
    }

    /// The replay server takes priority updates here.
    pub fn priorities_subscriber(&self) -> Result<PrioritiesSubscriber, TransportError> {
        self.slice_inlet(&self.topology.priorities, MessageKind::PriorityUpdates)
    }

    /// The replay server publishes its statistics here.
    pub fn replay_stats_publisher(&self) -> Result<ReplayStatsPublisher, TransportError> {
        self.value_outlet(
            &self.topology.replay_stats,
            MessageKind::ReplayStats,
            SenderId::REPLAY,
        )
        .map(ValuePublisher)
    }

    /// The launcher reads replay statistics here.
    pub fn replay_stats_subscriber(&self) -> Result<ReplayStatsSubscriber, TransportError> {
        self.value_inlet(&self.topology.replay_stats, MessageKind::ReplayStats)
    }

    /// The learner publishes its statistics here.
    pub fn learner_stats_publisher(&self) -> Result<LearnerStatsPublisher, TransportError> {
        self.value_outlet(
            &self.topology.learner_stats,
            MessageKind::LearnerStats,
            SenderId::LEARNER,
        )
        .map(ValuePublisher)
    }

    /// The launcher reads learner statistics here.
    pub fn learner_stats_subscriber(&self) -> Result<LearnerStatsSubscriber, TransportError> {
        self.value_inlet(&self.topology.learner_stats, MessageKind::LearnerStats)
    }
}

/// Batches of transitions, actor -> replay.
pub type TransitionsPublisher = SlicePublisher<Transition, Header>;
/// See [`TransitionsPublisher`].
pub type TransitionsSubscriber = SliceSubscriber<Transition, Header>;
/// PPO's rollout segments, actor -> learner.
pub type RolloutsPublisher = SlicePublisher<f32, RolloutHeader>;
/// See [`RolloutsPublisher`].
pub type RolloutsSubscriber = SliceSubscriber<f32, RolloutHeader>;
/// Episode summaries, actor -> launcher.
pub type EpisodesPublisher = ValuePublisher<EpisodeSummary>;
/// See [`EpisodesPublisher`].
pub type EpisodesSubscriber = ValueSubscriber<EpisodeSummary>;
/// Policy weights, learner -> actors.
pub type WeightsPublisher = SlicePublisher<u8, PolicyWeightsHeader>;
/// See [`WeightsPublisher`].
pub type WeightsSubscriber = SliceSubscriber<u8, PolicyWeightsHeader>;
/// Priority updates, learner -> replay.
pub type PrioritiesPublisher = SlicePublisher<PriorityUpdate, Header>;
/// See [`PrioritiesPublisher`].
pub type PrioritiesSubscriber = SliceSubscriber<PriorityUpdate, Header>;
/// Replay statistics, replay -> launcher.
pub type ReplayStatsPublisher = ValuePublisher<ReplayStats>;
/// See [`ReplayStatsPublisher`].
pub type ReplayStatsSubscriber = ValueSubscriber<ReplayStats>;
/// Learner statistics, learner -> launcher.
pub type LearnerStatsPublisher = ValuePublisher<LearnerStats>;
/// See [`LearnerStatsPublisher`].
pub type LearnerStatsSubscriber = ValueSubscriber<LearnerStats>;
