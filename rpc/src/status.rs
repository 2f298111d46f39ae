//! `StatusService`: what the learner is doing, for `crowdnav status`. The learner owns a
//! [`SharedStatus`] and updates it from its loop (the `record_*` methods take what the loop
//! already has: admission results, `ReplayStore::stats()`, the batches it trains on); the
//! service answers with a copy plus the server's own refusal counters.

use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;
use crowdnav_replay::{Reject, ReplayStats, Rollout};
use tonic::{Request, Response, Status};

use crate::conn::{ClientOptions, connect};
use crate::pb::status_service_client::StatusServiceClient;
use crate::pb::status_service_server::StatusService;
use crate::pb::{ActorStatus, StatusRequest};
use crate::server::ServerCounters;

pub use crate::pb::StatusSnapshot;

/// Actors the status lists one by one.
pub const MAX_ACTORS: usize = 256;
/// The entry that counts the senders past [`MAX_ACTORS`].
pub const OTHER_ACTORS: &str = "(other senders)";

/// The learner's status, shared between its loop (writer) and the status service (reader).
pub type SharedStatus = Arc<Mutex<StatusSnapshot>>;

fn now_unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The actor a rollout source names: the last segment of its key, as in the zenoh key
/// `crowdnav/<run>/rollouts/<actor>` and the gRPC source `grpc/<peer>/rollouts/<actor>`.
fn actor_of(source: &str) -> &str {
    source.rsplit('/').next().unwrap_or(source)
}

impl StatusSnapshot {
    /// A snapshot of run `run`, ready to share.
    pub fn shared(run: &str) -> SharedStatus {
        Arc::new(Mutex::new(StatusSnapshot { run: run.to_string(), updated_unix_ms: now_unix_ms(), ..Default::default() }))
    }

    /// The entry of actor `id`; past [`MAX_ACTORS`] entries, new ids share one entry
    /// ([`OTHER_ACTORS`]), so messages on ever new keys cannot grow the status without bound.
    fn actor(&mut self, id: &str) -> &mut ActorStatus {
        let id = if self.actors.len() >= MAX_ACTORS && !self.actors.iter().any(|a| a.actor_id == id) { OTHER_ACTORS } else { id };
        let i = match self.actors.iter().position(|a| a.actor_id == id) {
            Some(i) => i,
            None => {
                self.actors.push(ActorStatus { actor_id: id.to_string(), ..Default::default() });
                self.actors.len() - 1
            }
        };
        &mut self.actors[i]
    }

    /// Counts one admission result (`ReplayStore::admit_bytes`) against the sending actor.
    pub fn record_admission(&mut self, source: &str, result: &Result<(), Reject>) {
        let now = now_unix_ms();
        let actor = self.actor(actor_of(source));
        actor.last_seen_unix_ms = now;
        match result {
            Ok(()) => actor.accepted += 1,
            Err(e) => *actor.rejected.entry(e.kind().to_string()).or_default() += 1,
        }
        self.updated_unix_ms = now;
    }

    /// The known actors with nothing in `queued`, each with the refusals of its chunks so far
    /// (`a1 (refused: 3 out_of_range)`): a sync run waits for them, and an actor whose chunks
    /// are refused looks, from the queue alone, like a dead one.
    pub fn silent_actors(&self, queued: &std::collections::BTreeSet<&str>) -> Vec<String> {
        self.actors
            .iter()
            .filter(|a| !queued.contains(a.actor_id.as_str()))
            .map(|a| {
                let mut refused: Vec<_> = a.rejected.iter().collect();
                refused.sort();
                if refused.is_empty() {
                    a.actor_id.clone()
                } else {
                    let counts: Vec<String> = refused.iter().map(|(kind, n)| format!("{n} {kind}")).collect();
                    format!("{} (refused: {})", a.actor_id, counts.join(", "))
                }
            })
            .collect()
    }

    /// Copies the replay store's totals.
    pub fn record_replay(&mut self, stats: &ReplayStats) {
        self.queue_depth = stats.queue_depth as u64;
        self.accepted = stats.accepted;
        self.rejected = stats.rejected.clone();
        self.dropped_stale = stats.dropped_stale;
        self.updated_unix_ms = now_unix_ms();
    }

    /// Notes the policy version each actor's chunks had when the learner, at `learner_version`,
    /// trained on them.
    pub fn record_batch(&mut self, batch: &[Rollout], learner_version: u64) {
        for r in batch {
            let actor = self.actor(&r.actor_id);
            actor.policy_version = r.policy_version;
            actor.version_lag = learner_version.saturating_sub(r.policy_version);
        }
        self.updated_unix_ms = now_unix_ms();
    }

    /// Sets the learner's counters and throughput.
    pub fn record_progress(&mut self, version: u64, env_steps: u64, episodes: u64, env_steps_per_s: f64) {
        (self.version, self.env_steps, self.episodes, self.env_steps_per_s) = (version, env_steps, episodes, env_steps_per_s);
        self.updated_unix_ms = now_unix_ms();
    }
}

pub(crate) struct StatusServer {
    pub(crate) status: SharedStatus,
    pub(crate) counters: Arc<ServerCounters>,
}

#[tonic::async_trait]
impl StatusService for StatusServer {
    async fn get(&self, _: Request<StatusRequest>) -> Result<Response<StatusSnapshot>, Status> {
        let mut snapshot = self.status.lock().map_err(|_| Status::internal("the learner's status lock is poisoned"))?.clone();
        snapshot.rpc_unauthenticated = self.counters.unauthenticated();
        snapshot.rpc_oversized = self.counters.oversized();
        Ok(Response::new(snapshot))
    }
}

/// Asks a learner's server for its status.
pub async fn fetch_status(url: &str, opts: &ClientOptions) -> anyhow::Result<StatusSnapshot> {
    let mut client = StatusServiceClient::new(connect(url, opts).await?);
    Ok(client.get(StatusRequest {}).await.with_context(|| format!("{url}: Status"))?.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn admissions_and_batches_are_kept_per_actor() {
        let mut s = StatusSnapshot::default();
        s.record_admission("crowdnav/run/rollouts/a0", &Ok(()));
        s.record_admission("grpc/127.0.0.1/rollouts/a1", &Err(Reject::Duplicate { got: 1, last: 1 }));
        s.record_admission("grpc/127.0.0.1/rollouts/a1", &Err(Reject::Duplicate { got: 1, last: 2 }));
        let rollout = Rollout { actor_id: "a0".into(), policy_version: 4, ..Rollout::default() };
        s.record_batch(&[rollout], 6);
        assert_eq!(s.actors.len(), 2);
        assert_eq!((s.actors[0].accepted, s.actors[0].policy_version, s.actors[0].version_lag), (1, 4, 2));
        assert_eq!(s.actors[1].rejected.get("duplicate"), Some(&2));
    }

    #[test]
    fn a_silent_actor_is_named_with_its_refused_chunks() {
        let mut s = StatusSnapshot::default();
        s.record_admission("crowdnav/run/rollouts/a0", &Ok(()));
        s.record_admission("crowdnav/run/rollouts/a1", &Ok(()));
        s.record_admission("crowdnav/run/rollouts/a2", &Err(Reject::Unauthenticated));
        for _ in 0..3 {
            s.record_admission("crowdnav/run/rollouts/a1", &Err(Reject::OutOfRange { field: "spatial", value: 1e9, bound: 1e6 }));
        }
        s.record_admission("crowdnav/run/rollouts/a1", &Err(Reject::Duplicate { got: 1, last: 1 }));
        let queued = ["a0"].into_iter().collect();
        assert_eq!(s.silent_actors(&queued), ["a1 (refused: 1 duplicate, 3 out_of_range)", "a2 (refused: 1 unauthenticated)"]);
        let all = ["a0", "a1", "a2"].into_iter().collect();
        assert!(s.silent_actors(&all).is_empty());
    }

    #[test]
    fn messages_on_ever_new_keys_share_one_entry_past_the_limit() {
        let mut s = StatusSnapshot::default();
        for i in 0..MAX_ACTORS + 100 {
            s.record_admission(&format!("crowdnav/run/rollouts/x{i}"), &Err(Reject::Unauthenticated));
        }
        assert_eq!(s.actors.len(), MAX_ACTORS + 1);
        let other = s.actors.iter().find(|a| a.actor_id == OTHER_ACTORS).unwrap();
        assert_eq!(other.rejected.get("unauthenticated"), Some(&100));
        // A known actor keeps its own entry.
        s.record_admission("crowdnav/run/rollouts/x3", &Ok(()));
        assert_eq!(s.actors[3].accepted, 1);
    }
}
