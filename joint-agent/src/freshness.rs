//! How late a sensor sample reaches the agent, without synchronised clocks, so an agent
//! that steps on zenoh's receive thread can shed a backlog.
//!
//! The plant stamps each sample on its own clock and the agent notes the arrival on its
//! clock. Their difference is the clocks' offset plus the transit time, so the smallest
//! difference seen recently stands for the offset plus the quickest transit, and a
//! sample's difference above it is how much later than the quickest it came: its
//! *lateness*. A sample later than one period may have a newer one right behind it. An
//! agent stepping from a queue skips to the newest queued sample; one stepping on the
//! receive thread sees no queue, and without this stepped every sample of a backlog, each
//! with its put, which under overload (32 agents on two cores) let the backlog, and the
//! loop latency, grow to seconds. It holds a late sample back for a moment instead, so
//! that a newer one can replace it. (Shedding late samples outright was tried and
//! measured wrong: a lasting rise of the path's latency, J1 behind the test's relay,
//! made every sample "late" until the reference caught up, and J1 latched `StaleSensor`.)
//!
//! The minimum is taken over the last one to two half-windows of samples, so the
//! estimate follows a drift of the two clocks; it starts again when the plant's stamps go
//! backwards (a restarted plant stamps from zero) or when the caller says so
//! ([`Freshness::restart`]: the agent does when late samples keep turning out to be the
//! newest, i.e. the path itself has become slower).

/// The recent quickest arrival, and each sample's lateness against it.
#[derive(Debug, Clone)]
pub struct Freshness {
    half_window: u32,
    in_block: u32,
    block_min_ns: Option<i128>,
    previous_block_min_ns: Option<i128>,
    last_stamp_ns: Option<u64>,
}

impl Freshness {
    /// The minimum covers the last `window_samples / 2` to `window_samples` samples.
    pub fn new(window_samples: u32) -> Self {
        Self {
            half_window: (window_samples / 2).max(1),
            in_block: 0,
            block_min_ns: None,
            previous_block_min_ns: None,
            last_stamp_ns: None,
        }
    }

    /// Forgets the reference: the next samples set a new one (the path's latency has
    /// risen for good, as the caller has seen).
    pub fn restart(&mut self) {
        self.previous_block_min_ns = None;
        self.block_min_ns = None;
        self.in_block = 0;
    }

    /// A sample stamped `stamped_ns` (the plant's clock) arrived at `arrival_ns` (the
    /// agent's clock): its lateness in ns, 0 for the quickest of the window.
    pub fn observe(&mut self, arrival_ns: u64, stamped_ns: u64) -> u64 {
        if self.last_stamp_ns.is_some_and(|last| stamped_ns < last) {
            // Another plant (restarted): its clock has another offset.
            self.restart();
        }
        self.last_stamp_ns = Some(stamped_ns);
        let difference = i128::from(arrival_ns) - i128::from(stamped_ns);
        let block_min = self.block_min_ns.map_or(difference, |m| m.min(difference));
        let quickest = self
            .previous_block_min_ns
            .map_or(block_min, |m| m.min(block_min));
        self.block_min_ns = Some(block_min);
        self.in_block += 1;
        if self.in_block >= self.half_window {
            self.previous_block_min_ns = self.block_min_ns.take();
            self.in_block = 0;
        }
        u64::try_from(difference - quickest).unwrap_or(0)
    }
}

/// Late samples in a row that turn out to be the newest before [`LateGate`] takes a new
/// latency reference.
pub const LATE_NEWEST_BEFORE_RESTART: u32 = 10;

/// What a receive-thread agent does with an arriving sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// Step it now. `replaced` says a held late sample was dropped for it.
    StepNow { replaced: bool },
    /// Late: held for the next time-keeping visit. `replaced` as above.
    Held { replaced: bool },
}

/// A receive-thread agent's handling of late samples: a sample more than `max_lateness_ns`
/// late is held, a newer arrival replaces it (as a queue skips to its newest), and the
/// agent's once-a-period visit steps what is still held. When held samples keep being
/// the newest ([`LATE_NEWEST_BEFORE_RESTART`] visits in a row), the path has become
/// slower rather than backed up, and the reference starts again.
#[derive(Debug, Clone)]
pub struct LateGate<T> {
    freshness: Freshness,
    max_lateness_ns: u64,
    held: Option<T>,
    newest_in_a_row: u32,
}

impl<T> LateGate<T> {
    pub fn new(window_samples: u32, max_lateness_ns: u64) -> Self {
        Self {
            freshness: Freshness::new(window_samples),
            max_lateness_ns,
            held: None,
            newest_in_a_row: 0,
        }
    }

    /// A sample the core would take arrived at `arrival_ns`, stamped `stamped_ns`.
    pub fn arrive(&mut self, arrival_ns: u64, stamped_ns: u64, sample: T) -> (Arrival, Option<T>) {
        let late = self.freshness.observe(arrival_ns, stamped_ns) > self.max_lateness_ns;
        if late {
            let replaced = self.held.replace(sample).is_some();
            (Arrival::Held { replaced }, None)
        } else {
            self.newest_in_a_row = 0;
            let replaced = self.held.take().is_some();
            (Arrival::StepNow { replaced }, Some(sample))
        }
    }

    /// Whether a late sample is held for the next visit.
    pub fn holds(&self) -> bool {
        self.held.is_some()
    }

    /// The time-keeping visit: the held sample, if nothing newer replaced it.
    pub fn visit(&mut self) -> Option<T> {
        let held = self.held.take()?;
        self.newest_in_a_row += 1;
        if self.newest_in_a_row >= LATE_NEWEST_BEFORE_RESTART {
            self.freshness.restart();
            self.newest_in_a_row = 0;
        }
        Some(held)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn lateness_is_measured_against_the_quickest_transit_whatever_the_offset() {
        // The agent's clock runs 5 s behind the plant's.
        let offset = 5_000 * MS;
        let mut f = Freshness::new(1000);
        let mut lateness = Vec::new();
        for (tick, transit_us) in [(1u64, 200u64), (2, 120), (3, 150), (4, 2_120), (5, 121)] {
            let stamped = offset + tick * MS;
            lateness.push(f.observe(stamped - offset + transit_us * 1000, stamped));
        }
        // The first is its own reference; the others against 120 us.
        assert_eq!(lateness, vec![0, 0, 30_000, 2_000_000, 1_000]);
    }

    #[test]
    fn a_backlog_shows_as_growing_lateness() {
        let mut f = Freshness::new(1000);
        for tick in 0..100u64 {
            assert_eq!(f.observe(tick * MS + 100_000, tick * MS), 0);
        }
        // A 10 ms stall, then the ten held samples at once.
        let released = 110 * MS;
        let late: Vec<u64> = (100..110u64)
            .map(|tick| f.observe(released, tick * MS))
            .collect();
        assert_eq!(late[0], 10 * MS - 100_000);
        assert_eq!(late[9], MS - 100_000);
        assert!(late.windows(2).all(|w| w[0] > w[1]), "{late:?}");
    }

    #[test]
    fn the_reference_follows_the_window_and_a_restarted_plant() {
        let mut f = Freshness::new(10);
        // One very quick sample, then 20 samples 500 us slower: after at most a window
        // the quick one no longer counts.
        assert_eq!(f.observe(MS, MS), 0);
        let late: Vec<u64> = (2..22u64)
            .map(|tick| f.observe(tick * MS + 500_000, tick * MS))
            .collect();
        assert_eq!(late[0], 500_000);
        assert_eq!(*late.last().unwrap(), 0);
        // A restarted plant stamps from zero: the old reference goes with it.
        assert_eq!(f.observe(30 * MS, 0), 0);
        assert_eq!(f.observe(31 * MS + 200_000, MS), 200_000);
    }

    #[test]
    fn a_backlog_costs_one_step_and_a_slower_path_is_taken_up_again() {
        let mut gate = LateGate::new(1000, MS);
        for tick in 0..50u64 {
            let (arrival, step) = gate.arrive(tick * MS + 100_000, tick * MS, tick);
            assert_eq!(
                (arrival, step),
                (Arrival::StepNow { replaced: false }, Some(tick))
            );
        }
        // An 11 ms stall, then the ten held samples and tick 60 at once: only 60, the one
        // a period late, is stepped, the nine replaced and the last late one dropped for
        // it.
        let released = 61 * MS + 100_000;
        let mut replaced = 0;
        for tick in 50..60u64 {
            match gate.arrive(released, tick * MS, tick) {
                (Arrival::Held { replaced: r }, None) => replaced += u32::from(r),
                other => panic!("tick {tick}: {other:?}"),
            }
        }
        assert_eq!(replaced, 9);
        assert_eq!(
            gate.arrive(released, 60 * MS, 60),
            (Arrival::StepNow { replaced: true }, Some(60))
        );
        assert_eq!(gate.visit(), None);

        // From tick 61 on the path takes 5 ms more, for good: each sample is held and the
        // visit steps it (nothing newer came), until after LATE_NEWEST_BEFORE_RESTART
        // such visits the reference starts again and samples step at once.
        let mut held_ticks = 0;
        for tick in 61..100u64 {
            match gate.arrive(tick * MS + 5_100_000, tick * MS, tick) {
                (Arrival::Held { replaced: false }, None) => {
                    held_ticks += 1;
                    assert_eq!(gate.visit(), Some(tick));
                }
                (Arrival::StepNow { replaced: false }, Some(t)) => assert_eq!(t, tick),
                other => panic!("tick {tick}: {other:?}"),
            }
        }
        assert_eq!(held_ticks, LATE_NEWEST_BEFORE_RESTART);
    }
}
