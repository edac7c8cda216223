//! The requests waiting for a planner, fair across vehicles: per vehicle only the newest waits
//! (it takes over the older one's turn), vehicles are served round robin (a vehicle goes to the
//! back of the line when a worker takes its request, and a newer request of a waiting vehicle
//! keeps its place), each vehicle at most once per `min_interval` and by one worker at a time,
//! and at most `limit` vehicles wait in total.
//!
//! Bounds: one waiting request per vehicle (an older request of a car is never worth planning
//! once a newer one came); `limit` waiting vehicles in all (`--queue-limit`,
//! [`DEFAULT_LIMIT`]). When a request of a vehicle that is not waiting finds the queue full, one
//! request is dropped (counted, and logged at `WARN` at most every [`DROP_WARN_EVERY`]): of the
//! waiting ones and the newcomer, the one whose vehicle asked least steadily, by its
//! **activity** (its requests, each decaying with [`ACTIVITY_TAU`]; ties: the one received
//! longest ago, so the newcomer wins a tie). A car asking at 5 Hz scores about 10, an id that
//! asks once 1, so a flood spread over many ids churns its own requests and cannot push the car
//! out (dropping merely the oldest did: 20 new ids per 0.2 s in a queue of 16 dropped the car
//! before each of its turns). Activity is kept for at most [`ACTIVITY_PER_SLOT`] x `limit`
//! vehicles (the less active half forgotten when full).
//!
//! With round robin a car waits at most one round for its plan: one plan (or one stale drop,
//! which costs nothing) for each vehicle ahead of it, however many requests the others send and
//! however long their planning takes. The old order (oldest received first) put a car's
//! request at the back each time it superseded its own older one: a car asking every 0.2 s among
//! 200 ids flooding at 0.5 Hz each waited behind the flood for as long as it lasted.

use rstp_proto::wire::PlanRequest;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tracing::warn;

/// Default bound on the vehicles waiting at once (`--queue-limit`): well above the fleet one
/// server plans for (a worker plans a few to a few tens of requests a second), small enough
/// that a round over a full queue stays short.
pub const DEFAULT_LIMIT: usize = 64;

/// Drops for the bound are logged at most this often (with the count since the last warning).
pub const DROP_WARN_EVERY: Duration = Duration::from_secs(5);

/// Time constant of a vehicle's activity (s): each request adds 1, decaying as exp(-t / tau).
pub const ACTIVITY_TAU: f64 = 2.0;

/// Vehicles whose activity is kept, per waiting slot (at most [`ACTIVITY_MAX`]): when the table
/// is full, the less active half is forgotten. A car's first request has standing until
/// `limit x ACTIVITY_PER_SLOT / 2` other ids have asked (2,048 by default, 0.2 s at 10,000
/// new ids a second); from its second request on it is more active than any id that asked once.
pub const ACTIVITY_PER_SLOT: usize = 64;

/// The most vehicles whose activity is kept.
pub const ACTIVITY_MAX: usize = 65_536;

/// A vehicle's decayed request count.
#[derive(Clone, Copy)]
struct Activity {
    score: f64,
    at: Instant,
}

impl Activity {
    fn at(&self, now: Instant) -> f64 {
        self.score * (-now.saturating_duration_since(self.at).as_secs_f64() / ACTIVITY_TAU).exp()
    }
}

struct Pending {
    req: PlanRequest,
    received: Instant,
}

#[derive(Default)]
struct State {
    /// Per waiting vehicle its newest request.
    pending: HashMap<String, Pending>,
    /// The waiting vehicles in turn order (each once; exactly the keys of `pending`).
    order: VecDeque<String>,
    last_start: HashMap<String, Instant>,
    /// How steadily each vehicle asks (bounded; see [`ACTIVITY_PER_SLOT`]).
    activity: HashMap<String, Activity>,
    busy: HashSet<String>,
    shutdown: bool,
    /// Requests dropped for the bound, in all and since the last warning.
    dropped: u64,
    unwarned: u64,
    last_warn: Option<Instant>,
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
    limit: usize,
}

impl Queue {
    /// A queue of at most [`DEFAULT_LIMIT`] waiting vehicles.
    pub fn new(min_interval: Duration) -> Self {
        Self::with_limit(min_interval, DEFAULT_LIMIT)
    }

    /// A queue of at most `limit` (at least 1) waiting vehicles.
    pub fn with_limit(min_interval: Duration, limit: usize) -> Self {
        Self { state: Mutex::new(State::default()), cv: Condvar::new(), min_interval, limit: limit.max(1) }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A worker that panicked while holding the lock leaves consistent data (plain maps).
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues a request; returns true when it replaced an older one of the same vehicle (which
    /// keeps its turn). A new vehicle in a full queue drops the least active vehicle's request:
    /// a waiting one's, or its own.
    pub fn push(&self, req: PlanRequest) -> bool {
        let now = Instant::now();
        let mut s = self.lock();
        let score = self.count_request(&mut s, &req.vehicle, now);
        if let Some(p) = s.pending.get_mut(&req.vehicle) {
            *p = Pending { req, received: now };
            drop(s);
            self.cv.notify_one();
            return true;
        }
        if s.pending.len() >= self.limit && !self.make_room(&mut s, &req.vehicle, score, now) {
            return false;
        }
        // Only starts within the interval matter; forget the others (a flood of ids).
        if s.last_start.len() > self.limit {
            let min_interval = self.min_interval;
            s.last_start.retain(|_, t| now.duration_since(*t) < min_interval);
        }
        s.order.push_back(req.vehicle.clone());
        s.pending.insert(req.vehicle.clone(), Pending { req, received: now });
        drop(s);
        self.cv.notify_one();
        false
    }

    /// Adds one request to the vehicle's activity; returns the new score.
    fn count_request(&self, s: &mut State, vehicle: &str, now: Instant) -> f64 {
        let score = s.activity.get(vehicle).map_or(0.0, |a| a.at(now)) + 1.0;
        let capacity = (self.limit * ACTIVITY_PER_SLOT).min(ACTIVITY_MAX);
        if !s.activity.contains_key(vehicle) && s.activity.len() >= capacity {
            // Forget the less active half (amortised O(1) a request).
            let mut all: Vec<(f64, String)> = s.activity.iter().map(|(v, a)| (a.at(now), v.clone())).collect();
            let cut = all.len() / 2;
            all.select_nth_unstable_by(cut, |a, b| a.0.total_cmp(&b.0));
            for (_, v) in &all[..cut] {
                s.activity.remove(v);
            }
        }
        s.activity.insert(vehicle.to_string(), Activity { score, at: now });
        score
    }

    /// The queue is full and `vehicle` (activity `score`) is not waiting: drops the request of
    /// the least active waiting vehicle (ties: received longest ago) unless every waiting one
    /// is more active than `vehicle`; then its own request is dropped and false returned.
    fn make_room(&self, s: &mut State, vehicle: &str, score: f64, now: Instant) -> bool {
        let activity = |v: &str| s.activity.get(v).map_or(0.0, |a| a.at(now));
        let least = s
            .pending
            .iter()
            .map(|(v, p)| (v, activity(v), p.received))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.2.cmp(&b.2)))
            .map(|(v, a, r)| (v.clone(), a, r));
        let (dropped, age, admitted) = match least {
            Some((v, a, received)) if a <= score => {
                s.pending.remove(&v);
                s.order.retain(|w| w != &v);
                (v, now.duration_since(received), true)
            }
            _ => (vehicle.to_string(), Duration::ZERO, false),
        };
        self.count_drop(s, &dropped, age, now);
        admitted
    }

    /// Counts a request dropped for the bound; warns at most every [`DROP_WARN_EVERY`].
    fn count_drop(&self, s: &mut State, victim: &str, age: Duration, now: Instant) {
        s.dropped += 1;
        s.unwarned += 1;
        if s.last_warn.is_none_or(|t| now.duration_since(t) >= DROP_WARN_EVERY) {
            warn!(
                vehicle = %victim,
                waited_ms = age.as_secs_f64() * 1e3,
                dropped = s.unwarned,
                dropped_total = s.dropped,
                limit = self.limit,
                "request queue full (--queue-limit vehicles waiting): dropped the request of the vehicle that asked least steadily (the count since the last warning)"
            );
            s.last_warn = Some(now);
            s.unwarned = 0;
        }
    }

    /// Requests dropped so far because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.lock().dropped
    }

    /// Waits for the next eligible request (None after [`Queue::shutdown`]): the first vehicle
    /// in turn order that no worker is planning for and whose interval has passed.
    pub fn pop(&self) -> Option<Job> {
        let mut s = self.lock();
        loop {
            if s.shutdown {
                return None;
            }
            let now = Instant::now();
            let mut pick: Option<usize> = None;
            let mut next_ready: Option<Instant> = None;
            for (i, v) in s.order.iter().enumerate() {
                if s.busy.contains(v) {
                    continue;
                }
                let ready = s.last_start.get(v).map_or(now, |t| *t + self.min_interval);
                if ready <= now {
                    pick = Some(i);
                    break;
                }
                next_ready = Some(next_ready.map_or(ready, |n: Instant| n.min(ready)));
            }
            if let Some(v) = pick.and_then(|i| s.order.remove(i)) {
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

    /// Takes the next job and marks it done (planned); returns its vehicle and id.
    fn serve_one(q: &Queue) -> (String, u64) {
        let j = q.pop().unwrap();
        q.done(&j.req.vehicle);
        (j.req.vehicle, j.req.request_id)
    }

    #[test]
    fn newest_request_per_vehicle_keeps_the_vehicles_turn_rate_limited() {
        let q = Queue::new(Duration::from_millis(100));
        assert!(!q.push(req("a", 1)));
        assert!(!q.push(req("b", 1)));
        assert!(q.push(req("a", 2)), "a's first request is superseded");
        // a came first: its newer request takes its turn (the old queue served b first).
        let j = q.pop().unwrap();
        assert_eq!((j.req.vehicle.as_str(), j.req.request_id), ("a", 2));
        let j = q.pop().unwrap();
        assert_eq!((j.req.vehicle.as_str(), j.req.request_id), ("b", 1));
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
    fn vehicles_are_served_round_robin_however_often_they_ask() {
        let q = Queue::with_limit(Duration::ZERO, 16);
        for v in ["a", "b", "c"] {
            q.push(req(v, 1));
        }
        assert_eq!(serve_one(&q), ("a".into(), 1));
        // a asks again at once, and again: behind b and c, and only its newest is planned.
        q.push(req("a", 2));
        q.push(req("a", 3));
        q.push(req("c", 2));
        assert_eq!(serve_one(&q), ("b".into(), 1));
        q.push(req("b", 2));
        assert_eq!(serve_one(&q), ("c".into(), 2));
        assert_eq!(serve_one(&q), ("a".into(), 3));
        assert_eq!(serve_one(&q), ("b".into(), 2));
        // A vehicle being planned for keeps its place for its next request, but is skipped
        // until its worker is done.
        q.push(req("a", 4));
        q.push(req("b", 3));
        let j = q.pop().unwrap();
        assert_eq!(j.req.vehicle, "a");
        q.push(req("a", 5));
        assert_eq!(serve_one(&q), ("b".into(), 3));
        q.done("a");
        assert_eq!(serve_one(&q), ("a".into(), 5));
    }

    #[test]
    fn a_car_among_200_flooding_ids_is_served_within_the_first_round() {
        // 200 ids ask once every 2 s, the car every 0.2 s (one request of it per 20 of the
        // flood); each step the worker plans one. The old queue (oldest received first) put
        // the car's renewed request behind every waiting flood request, for ever.
        let q = Queue::with_limit(Duration::ZERO, 256);
        let flood = |k: usize| req(&format!("f{:03}", k % 200), k as u64);
        for k in 0..200 {
            q.push(flood(k));
        }
        let mut car_id = 0;
        let mut k = 200;
        let mut served_car = None;
        for pops in 1..=400 {
            for _ in 0..20 {
                q.push(flood(k));
                k += 1;
            }
            car_id += 1;
            q.push(req("car", car_id));
            let (v, id) = serve_one(&q);
            if v == "car" {
                assert_eq!(id, car_id, "the car's newest request is planned");
                served_car = Some(pops);
                break;
            }
        }
        let pops = served_car.expect("the car was never served in 400 plans");
        assert!(pops <= 201, "the car waited {pops} plans, more than one round of the 200 others");
        // And it is served once per round after that, not starved again.
        let mut since = 0;
        for _ in 0..1000 {
            for _ in 0..20 {
                q.push(flood(k));
                k += 1;
            }
            car_id += 1;
            q.push(req("car", car_id));
            since += 1;
            if serve_one(&q).0 == "car" {
                assert!(since <= 201, "{since} plans between two of the car's");
                since = 0;
            }
        }
        assert!(since <= 201);
    }

    #[test]
    fn at_most_limit_vehicles_wait_and_the_oldest_received_is_dropped() {
        let q = Queue::with_limit(Duration::ZERO, 4);
        for v in ["a", "b", "c", "d"] {
            assert!(!q.push(req(v, 1)));
        }
        // a renews its request; e and f find the queue full: b, then c (as active as e and f,
        // received longest ago) go.
        q.push(req("a", 2));
        assert!(!q.push(req("e", 1)));
        assert!(!q.push(req("f", 1)));
        assert_eq!(q.dropped(), 2);
        let served: Vec<_> = (0..4).map(|_| serve_one(&q)).collect();
        let want: Vec<(String, u64)> = [("a", 2), ("d", 1), ("e", 1), ("f", 1)].iter().map(|(v, i)| (v.to_string(), *i)).collect();
        assert_eq!(served, want);
        // Superseding never drops anyone, and a flood of 10,000 ids leaves 4 waiting.
        for k in 0..10_000 {
            q.push(req(&format!("x{k}"), 1));
        }
        assert_eq!(q.lock().pending.len(), 4);
        assert_eq!(q.lock().order.len(), 4);
        assert_eq!(q.dropped(), 2 + 9_996);
        for k in 9_996..10_000 {
            assert_eq!(serve_one(&q), (format!("x{k}"), 1));
        }
        // Start times older than the interval are forgotten (here: all, the interval is zero).
        q.push(req("y", 1));
        assert!(q.lock().last_start.is_empty(), "{} start times kept", q.lock().last_start.len());
    }

    #[test]
    fn a_full_queue_drops_ids_that_ask_once_not_a_car_that_asks_steadily() {
        // Each step 20 new ids ask once, the car once, and one request is planned. Dropping the
        // request received longest ago dropped the car before each of its turns.
        let q = Queue::with_limit(Duration::ZERO, 4);
        let (mut k, mut car_id, mut since, mut car_plans) = (0, 0, 0, 0);
        for _ in 0..200 {
            for _ in 0..20 {
                q.push(req(&format!("once{k}"), 1));
                k += 1;
            }
            car_id += 1;
            q.push(req("car", car_id));
            since += 1;
            let (v, id) = serve_one(&q);
            if v == "car" {
                assert_eq!(id, car_id);
                car_plans += 1;
                since = 0;
            }
            // (Its first request has no standing yet: the next newcomers may drop it.)
            assert!(since <= if car_plans == 0 { 8 } else { 4 }, "{since} plans since the car's last, with 4 waiting at most");
        }
        assert!(car_plans >= 40, "{car_plans} plans for the car in 200");
        // The newcomers churned among themselves; activity is kept for 4 x 64 vehicles at most.
        assert!(q.dropped() > 3_000);
        assert!(q.lock().activity.len() <= 256);
        assert!(q.lock().activity.contains_key("car"));
        // Four cars as steady as each other fill the queue: a fifth, asking once, is refused.
        let q = Queue::with_limit(Duration::ZERO, 4);
        for _ in 0..3 {
            for v in ["a", "b", "c", "d"] {
                q.push(req(v, 1));
            }
        }
        assert!(!q.push(req("e", 1)));
        assert_eq!(q.dropped(), 1);
        let mut waiting: Vec<String> = q.lock().order.iter().cloned().collect();
        waiting.sort();
        assert_eq!(waiting, ["a", "b", "c", "d"]);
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
