//! The last stored transition keys of each actor. A client resends every transition it holds
//! no acknowledgement for (after a reconnect or a replay restart); those already stored are
//! recognised here and acknowledged without being stored twice.

use std::collections::{HashMap, HashSet, VecDeque};

use foldhash::fast::RandomState;

/// Keys kept per actor: four insert windows (a client has at most 256 transitions in flight).
pub const WINDOW: usize = 1024;

type Key = (u64, u32); // (episode_id, step)

#[derive(Default)]
pub struct RecentKeys {
    per_actor: HashMap<u32, (HashSet<Key, RandomState>, VecDeque<Key>), RandomState>,
}

impl RecentKeys {
    pub fn contains(&self, actor_id: u32, episode_id: u64, step: u32) -> bool {
        self.per_actor
            .get(&actor_id)
            .is_some_and(|(set, _)| set.contains(&(episode_id, step)))
    }

    pub fn forget(&mut self, actor_id: u32) {
        self.per_actor.remove(&actor_id);
    }

    /// Remembers a stored key, forgetting the actor's oldest beyond [`WINDOW`].
    pub fn insert(&mut self, actor_id: u32, episode_id: u64, step: u32) {
        let (set, order) = self.per_actor.entry(actor_id).or_default();
        if set.insert((episode_id, step)) {
            order.push_back((episode_id, step));
            if order.len() > WINDOW {
                let old = order.pop_front().expect("non-empty");
                set.remove(&old);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remembers_the_last_window_of_each_actor() {
        let mut r = RecentKeys::default();
        for step in 0..(WINDOW as u32 + 10) {
            r.insert(1, 7, step);
        }
        r.insert(2, 7, 0);
        assert!(!r.contains(1, 7, 9), "older than the window");
        assert!(r.contains(1, 7, 10) && r.contains(1, 7, WINDOW as u32 + 9));
        assert!(r.contains(2, 7, 0) && !r.contains(2, 7, 1) && !r.contains(1, 8, 10));
        r.insert(1, 7, WINDOW as u32 + 9); // a repeat does not push anything out
        assert!(r.contains(1, 7, 10));
    }
}
