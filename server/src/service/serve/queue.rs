//! The requests waiting for a planner: per vehicle only the newest, each vehicle at most once
//! per `min_interval`, served oldest-first across vehicles.

use rstp_proto::wire::PlanRequest;
use std::collections::{HashMap, HashSet};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

struct Pending {
    req: PlanRequest,
    received: Instant,
}

#[derive(Default)]
struct State {
    pending: HashMap<String, Pending>,
    last_start: HashMap<String, Instant>,
    busy: HashSet<String>,
    shutdown: bool,
}

/// A request taken by a worker; [`Queue::done`] must be called with its vehicle.
pub struct Job {
    pub req: PlanRequest,
    /// How long it waited in the queue.
    pub waited: Duration,
}

pub struct Queue {
    state: Mutex<State>,
    cv: Condvar,
    min_interval: Duration,
}

impl Queue {
    pub fn new(min_interval: Duration) -> Self {
        Self { state: Mutex::new(State::default()), cv: Condvar::new(), min_interval }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A worker that panicked while holding the lock leaves consistent data (plain maps).
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues a request; returns true when it replaced an older one of the same vehicle.
    pub fn push(&self, req: PlanRequest) -> bool {
        let mut s = self.lock();
        let replaced = s.pending.insert(req.vehicle.clone(), Pending { req, received: Instant::now() }).is_some();
        drop(s);
        self.cv.notify_one();
        replaced
    }

    /// Waits for the next eligible request (None after [`Queue::shutdown`]).
    pub fn pop(&self) -> Option<Job> {
        let mut s = self.lock();
        loop {
            if s.shutdown {
                return None;
            }
            let now = Instant::now();
            let mut best: Option<(&String, Instant)> = None;
            let mut next_ready: Option<Instant> = None;
            for (v, p) in &s.pending {
                if s.busy.contains(v) {
                    continue;
                }
                let ready = s.last_start.get(v).map_or(now, |t| *t + self.min_interval);
                if ready <= now {
                    if best.is_none_or(|(_, r)| p.received < r) {
                        best = Some((v, p.received));
                    }
                } else {
                    next_ready = Some(next_ready.map_or(ready, |n: Instant| n.min(ready)));
                }
            }
            if let Some((v, _)) = best {
                let v = v.clone();
                if let Some(p) = s.pending.remove(&v) {
                    s.busy.insert(v.clone());
                    s.last_start.insert(v, now);
                    return Some(Job { req: p.req, waited: now.duration_since(p.received) });
                }
            }
            let wait = next_ready.map_or(Duration::from_millis(500), |t| t.saturating_duration_since(now));
            s = self.cv.wait_timeout(s, wait.max(Duration::from_micros(100))).map(|(g, _)| g).unwrap_or_else(|e| e.into_inner().0);
        }
    }

    /// The worker finished the vehicle's job.
    pub fn done(&self, vehicle: &str) {
        self.lock().busy.remove(vehicle);
        self.cv.notify_all();
    }

    /// The worker finished the vehicle's job without planning (it dropped the request as stale):
    /// the job does not count against the vehicle's rate, so its next request is eligible at
    /// once. Otherwise a car that asks at about the service's rate can lock in phase with it:
    /// each request waits most of an interval, is stale when taken, and uses up the next slot.
    pub fn done_unplanned(&self, vehicle: &str) {
        let mut s = self.lock();
        s.busy.remove(vehicle);
        s.last_start.remove(vehicle);
        drop(s);
        self.cv.notify_all();
    }

    pub fn shutdown(&self) {
        self.lock().shutdown = true;
        self.cv.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::wire::WirePose;

    fn req(vehicle: &str, id: u64) -> PlanRequest {
        PlanRequest {
            v: 1,
            vehicle: vehicle.into(),
            request_id: id,
            stamp: 1.0,
            scene: "SS".into(),
            pose: WirePose { x: 0.0, y: 0.0, yaw: 0.0, speed: 0.0 },
            start_stamp: None,
            goal: None,
            obstacles: vec![],
            composition: None,
            tracked: None,
        }
    }

    #[test]
    fn newest_request_per_vehicle_oldest_vehicle_first_rate_limited() {
        let q = Queue::new(Duration::from_millis(100));
        assert!(!q.push(req("a", 1)));
        assert!(!q.push(req("b", 1)));
        assert!(q.push(req("a", 2)), "a's first request is superseded");
        let j = q.pop().unwrap();
        assert_eq!((j.req.vehicle.as_str(), j.req.request_id), ("b", 1));
        let j = q.pop().unwrap();
        assert_eq!((j.req.vehicle.as_str(), j.req.request_id), ("a", 2));
        q.done("a");
        q.done("b");
        // a was just planned: its next request waits for the interval.
        q.push(req("a", 3));
        let t = Instant::now();
        let j = q.pop().unwrap();
        assert_eq!(j.req.request_id, 3);
        assert!(t.elapsed() >= Duration::from_millis(80), "waited only {:?}", t.elapsed());
        q.shutdown();
        assert!(q.pop().is_none());
    }

    #[test]
    fn a_request_dropped_unplanned_does_not_use_up_the_vehicles_slot() {
        let q = Queue::new(Duration::from_millis(400));
        q.push(req("a", 1));
        let j = q.pop().unwrap();
        q.done_unplanned(&j.req.vehicle);
        q.push(req("a", 2));
        let t = Instant::now();
        assert_eq!(q.pop().unwrap().req.request_id, 2);
        assert!(t.elapsed() < Duration::from_millis(200), "waited {:?} for a slot nothing used", t.elapsed());
        // A planned one does.
        q.done("a");
        q.push(req("a", 3));
        let t = Instant::now();
        assert_eq!(q.pop().unwrap().req.request_id, 3);
        assert!(t.elapsed() >= Duration::from_millis(300), "waited only {:?}", t.elapsed());
    }
}
