//! The credit protocol of a lossless stream between two bridges, as two pure state machines:
//! no I/O and no clock of their own (callers pass `now_ns`), so losses, duplicates, reorders,
//! restarts of either side and a second publisher can all be scripted in unit tests.
//!
//! - The sender numbers messages `1, 2, 3 ...` within its epoch (one run of the sending
//!   bridge) and keeps every message until the receiver acknowledges it, at most [`WINDOW`]
//!   of them: while the window is full it takes nothing from its local producer, which so
//!   feels the remote consumer's back-pressure. Each message also names the oldest one the
//!   sender still holds, so a receiver that starts fresh knows where the stream stands.
//! - The receiver delivers in order only, and acknowledges only what its local bus took. A
//!   gap, a message its bus did not take, its own (re)start, its local consumer becoming
//!   ready, or the sender's liveliness token coming back (the session between them was
//!   re-made: whatever was in flight may be gone) all make it ask for everything unacked
//!   again: it bumps `rewinds` in its grant, and the sender resends from its oldest
//!   unacknowledged message at once. Duplicates that this produces are dropped.
//! - One sending epoch at a time: a message of a new epoch is refused (and counted) while the
//!   current sender is alive - its liveliness token is up, or it was heard within
//!   [`SENDER_SILENT_NS`] - and replaces it once it is gone.
//!
//! - A message the receiver has not acknowledged [`RTO_NS`] after it was sent, while the
//!   receiver keeps granting (it is alive and idle: a receiver busy delivering sends no
//!   grants), is sent again: Zenoh can lose a message without any of the signs above, e.g. on
//!   one of two links that two peers dialling each other made at once, closed as a duplicate
//!   (seen here once in 23 starts: the stream then waited for a message that never came).
//!
//! - Grants: the receiver grants at once for anything but an in-order delivery (a gap, a
//!   duplicate, a refusal, a rewind, a new sender), and for in-order deliveries once half the
//!   window is delivered since its last grant; otherwise its heartbeat carries the rest, every
//!   [`HEARTBEAT_NS`] while the stream is busy and every [`QUIET_HEARTBEAT_NS`] once nothing
//!   arrived for [`QUIET_AFTER_NS`] and no rewind is waiting (an idle bridge then wakes once in
//!   three seconds per stream, not thirty times). Exact still: every grant carries the whole state.
//!   Half the window, not every message: a put per message was one more Zenoh message and
//!   wake-up on both hosts per vector; the sender never waits on it below the window.
//!
//! Nothing is ever given up: a cut of any length ends with the resend, and a producer that
//! cannot wait that long counts its own undelivered messages (`block_timeout_ms`).

use std::collections::{BTreeSet, VecDeque};

/// Messages in flight per credited stream.
pub const WINDOW: usize = 4;
/// A rewind the sender has not answered within this long is asked for again.
pub const REASK_NS: u64 = 200_000_000;
/// A message unacknowledged this long after it was sent, while grants keep coming, is resent
/// (three of the receiver's 100 ms heartbeats).
pub const RTO_NS: u64 = 300_000_000;
/// The receiver's heartbeat while its stream is busy (and while a rewind waits).
pub const HEARTBEAT_NS: u64 = 100_000_000;
/// Its heartbeat once the stream is quiet: a message lost just before the pause (the only
/// loss no later message's gap reveals) is resent at the next one, within this plus
/// [`RTO_NS`]. Each beat wakes the receiving stream's thread and both hosts' Zenoh workers;
/// at 1 s the quiet beats of a set's four streams were a seventh of its idle wake-ups
/// (issue 31). A reconnect does not wait for it: the sender's returning token makes the
/// receiver grant at once, and what was sent before a cut the lease noticed is overdue then.
pub const QUIET_HEARTBEAT_NS: u64 = 3_000_000_000;
/// Quiet: nothing arrived for this long.
pub const QUIET_AFTER_NS: u64 = 1_000_000_000;

/// The receiver's heartbeat period, `since_arrival_ns` after the last message arrived.
pub fn heartbeat_ns(since_arrival_ns: u64, rewind_pending: bool) -> u64 {
    if rewind_pending || since_arrival_ns < QUIET_AFTER_NS {
        HEARTBEAT_NS
    } else {
        QUIET_HEARTBEAT_NS
    }
}

/// Whether the receiver sends `now` at once, `last` being what it last granted (see the
/// module docs, "Grants").
pub fn grant_now(last: &Grant, now: &Grant, delivered_in_order: bool) -> bool {
    !delivered_in_order
        || now.receiver != last.receiver
        || now.sender != last.sender
        || now.rewinds != last.rewinds
        || now.ready != last.ready
        || now.acked.saturating_sub(last.acked) >= (WINDOW / 2) as u64
}

/// Whether grant `g` asks the sender for everything unacknowledged again, after `previous`
/// (the last it had): the first grant, a new receiver, a rewind, a receiver's consumer that
/// became ready. A sender must see such a grant at once; any other can wait until it next
/// looks (its next message, its resend time).
pub fn asks(previous: Option<&Grant>, g: &Grant) -> bool {
    match previous {
        None => true,
        Some(p) => p.receiver != g.receiver || p.rewinds != g.rewinds || (g.ready && !p.ready),
    }
}

/// A sender whose liveliness token is gone and that has not been heard for this long is
/// taken for dead, even if the token's removal never arrived.
pub const SENDER_SILENT_NS: u64 = 3_000_000_000;

/// A receiving bridge's grant (the wire form is `wire::Credit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Grant {
    /// The receiving bridge's epoch: a new one means a receiver that has nothing in flight.
    pub receiver: u64,
    /// The sending epoch `acked` refers to (0: none followed yet).
    pub sender: u64,
    /// Newest seq of `sender` the local consumer has, all before it too.
    pub acked: u64,
    /// Bumped each time the receiver asks for everything unacknowledged again.
    pub rewinds: u64,
    /// The receiver's local consumer exists: only then may anything be sent.
    pub ready: bool,
}

/// One message as the sender puts it on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub epoch: u64,
    pub seq: u64,
    /// The oldest seq the sender still holds (every one before it was acknowledged).
    pub oldest: u64,
}

/// The sending side of one stream.
#[derive(Debug)]
pub struct Sender<T> {
    epoch: u64,
    next_seq: u64,
    /// (seq, when last sent, the message).
    unacked: VecDeque<(u64, u64, T)>,
    peer: Option<Grant>,
    /// The next seq to resend, while a resend is under way.
    resend_from: Option<u64>,
    /// Messages sent again.
    pub resent: u64,
}

impl<T> Sender<T> {
    pub fn new(epoch: u64) -> Sender<T> {
        Sender {
            epoch,
            next_seq: 1,
            unacked: VecDeque::new(),
            peer: None,
            resend_from: None,
            resent: 0,
        }
    }

    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The receiver's local consumer exists.
    pub fn ready(&self) -> bool {
        self.peer.is_some_and(|p| p.ready)
    }

    /// Messages sent and not yet acknowledged.
    pub fn in_flight(&self) -> usize {
        self.unacked.len()
    }

    fn oldest(&self) -> u64 {
        self.unacked.front().map_or(self.next_seq, |(s, _, _)| *s)
    }

    /// Takes a grant: drops what it acknowledges and starts a resend when the receiver asks,
    /// or when the oldest message has gone unacknowledged for [`RTO_NS`].
    pub fn on_grant(&mut self, g: Grant, now_ns: u64) {
        if g.sender == self.epoch {
            while self.unacked.front().is_some_and(|(s, _, _)| *s <= g.acked) {
                self.unacked.pop_front();
            }
        }
        let asks = asks(self.peer.as_ref(), &g);
        let overdue = self
            .unacked
            .front()
            .is_some_and(|(_, sent, _)| now_ns.saturating_sub(*sent) >= RTO_NS);
        if (asks || overdue) && g.ready && !self.unacked.is_empty() && self.resend_from.is_none() {
            self.resend_from = Some(self.oldest());
        }
        self.peer = Some(g);
    }

    /// When the oldest unacknowledged message is due to be sent again if no grant takes it
    /// ([`RTO_NS`] after it was last sent); none while nothing is in flight.
    pub fn resend_due_ns(&self) -> Option<u64> {
        self.unacked
            .front()
            .map(|(_, sent, _)| sent.saturating_add(RTO_NS))
    }

    /// Whether a new message may be taken from the local producer now.
    pub fn can_take(&self) -> bool {
        self.ready() && self.resend_from.is_none() && self.unacked.len() < WINDOW
    }

    /// Numbers a new message and keeps it until it is acknowledged.
    pub fn push(&mut self, msg: T, now_ns: u64) -> Header {
        let seq = self.next_seq;
        self.next_seq += 1;
        self.unacked.push_back((seq, now_ns, msg));
        Header {
            epoch: self.epoch,
            seq,
            oldest: self.oldest(),
        }
    }

    /// The next message to send again, while a resend is under way (and the receiver ready).
    pub fn next_resend(&mut self, now_ns: u64) -> Option<(Header, &T)> {
        if !self.ready() {
            return None;
        }
        let from = self.resend_from?;
        let oldest = self.oldest();
        let Some((seq, sent, msg)) = self.unacked.iter_mut().find(|(s, _, _)| *s >= from) else {
            self.resend_from = None;
            return None;
        };
        *sent = now_ns;
        self.resend_from = Some(*seq + 1);
        self.resent += 1;
        Some((
            Header {
                epoch: self.epoch,
                seq: *seq,
                oldest,
            },
            msg,
        ))
    }
}

/// One sending epoch at a time: the rule every receiving stream applies, credited or not.
#[derive(Debug, Default)]
pub struct EpochGate {
    current: Option<u64>,
    /// When the current sender was last heard (none once its token went).
    last_heard_ns: Option<u64>,
    alive: BTreeSet<u64>,
}

/// [`EpochGate::admit`]'s answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// The epoch followed so far.
    Same,
    /// A new epoch, followed from now on (the first, or the old one's sender is gone).
    New,
    /// Another epoch while the current sender lives.
    Refused,
}

impl EpochGate {
    fn alive(&self, epoch: u64, now_ns: u64) -> bool {
        self.alive.contains(&epoch)
            || self
                .last_heard_ns
                .is_some_and(|t| now_ns.saturating_sub(t) < SENDER_SILENT_NS)
    }

    /// Judges a message of `epoch`.
    pub fn admit(&mut self, epoch: u64, now_ns: u64) -> Admit {
        let verdict = match self.current {
            Some(cur) if cur == epoch => Admit::Same,
            Some(cur) if self.alive(cur, now_ns) => return Admit::Refused,
            _ => Admit::New,
        };
        self.current = Some(epoch);
        self.last_heard_ns = Some(now_ns);
        verdict
    }

    /// The epoch followed, if any.
    pub fn current(&self) -> Option<u64> {
        self.current
    }

    /// A sending bridge's liveliness token appeared or went; true when the current sender's
    /// came back (its session to us was made anew: what was in flight may be gone).
    pub fn on_token(&mut self, epoch: u64, up: bool) -> bool {
        if up {
            self.alive.insert(epoch) && self.current == Some(epoch)
        } else {
            self.alive.remove(&epoch);
            if self.current == Some(epoch) {
                self.last_heard_ns = None;
            }
            false
        }
    }
}

/// What to do with an arrived message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// In order: hand it to the local bus, then report [`Receiver::delivered`] or
    /// [`Receiver::undelivered`].
    Deliver,
    /// Already delivered (a resend): drop it.
    Duplicate,
    /// From a second sending bridge while the first is alive: drop and count it.
    Refused,
    /// Ahead of a gap: dropped, and everything from the gap on was asked for again.
    Early,
    /// The local consumer is not there yet: dropped; the sender resends once it is.
    NotReady,
}

/// The receiving side of one stream.
#[derive(Debug)]
pub struct Receiver {
    epoch: u64,
    gate: EpochGate,
    expected: u64,
    rewinds: u64,
    /// Where and when the last rewind was asked for.
    asked: Option<(u64, u64)>,
    /// When rewinds began to be asked for at `asked`'s position (re-asks keep it).
    asked_since: u64,
    ready: bool,
    pub duplicates: u64,
    pub refused: u64,
}

impl Receiver {
    pub fn new(epoch: u64) -> Receiver {
        Receiver {
            epoch,
            gate: EpochGate::default(),
            expected: 0,
            rewinds: 0,
            asked: None,
            asked_since: 0,
            ready: false,
            duplicates: 0,
            refused: 0,
        }
    }

    /// The grant to send now.
    pub fn grant(&self) -> Grant {
        Grant {
            receiver: self.epoch,
            sender: self.gate.current().unwrap_or(0),
            acked: if self.gate.current().is_some() {
                self.expected.saturating_sub(1)
            } else {
                0
            },
            rewinds: self.rewinds,
            ready: self.ready,
        }
    }

    /// The local consumer is connected: from now on messages are delivered.
    pub fn set_ready(&mut self, now_ns: u64) {
        if !self.ready {
            self.ready = true;
            self.ask_again(now_ns);
        }
    }

    fn ask_again(&mut self, now_ns: u64) {
        let recent = self
            .asked
            .is_some_and(|(at, t)| at == self.expected && now_ns.saturating_sub(t) < REASK_NS);
        if !recent {
            if self.asked.map(|(at, _)| at) != Some(self.expected) {
                self.asked_since = now_ns;
            }
            self.rewinds += 1;
            self.asked = Some((self.expected, now_ns));
        }
    }

    /// Judges an arrived message.
    pub fn on_message(&mut self, h: Header, now_ns: u64) -> Verdict {
        if !self.ready {
            return Verdict::NotReady;
        }
        match self.gate.admit(h.epoch, now_ns) {
            Admit::Refused => {
                self.refused += 1;
                return Verdict::Refused;
            }
            // A new sender (or this receiver's first): the stream stands at its oldest.
            Admit::New => {
                self.expected = h.oldest.max(1);
                self.asked = None;
            }
            Admit::Same => {}
        }
        if h.seq < self.expected {
            self.duplicates += 1;
            return Verdict::Duplicate;
        }
        if h.seq > self.expected {
            self.ask_again(now_ns);
            return Verdict::Early;
        }
        Verdict::Deliver
    }

    /// The local bus took message `seq`.
    pub fn delivered(&mut self, seq: u64) {
        if seq == self.expected {
            self.expected += 1;
        }
    }

    /// The local bus did not take message `seq` (its consumer stayed full, or none was there):
    /// not acknowledged, asked for again.
    pub fn undelivered(&mut self, _seq: u64, now_ns: u64) {
        self.ask_again(now_ns);
    }

    /// A sending bridge's liveliness token appeared or went.
    pub fn on_token(&mut self, epoch: u64, up: bool, now_ns: u64) {
        if self.gate.on_token(epoch, up) {
            // Its session to us was made anew: what was in flight may be gone.
            self.ask_again(now_ns);
        }
    }

    /// Whether a rewind first asked for within the last [`QUIET_AFTER_NS`] is still
    /// unanswered (nothing arrived since where it asked): the heartbeat stays fast meanwhile.
    /// The heartbeat's own re-asks (`tick`) do not extend it: a sender with nothing to resend
    /// never answers one, and an idle stream would otherwise never be quiet.
    pub fn rewind_pending(&self, now_ns: u64) -> bool {
        self.asked.is_some_and(|(at, _)| {
            at == self.expected && now_ns.saturating_sub(self.asked_since) < QUIET_AFTER_NS
        })
    }

    /// Called on every heartbeat: a rewind still unanswered is asked for again.
    pub fn tick(&mut self, now_ns: u64) {
        if let Some((at, t)) = self.asked {
            if at == self.expected && now_ns.saturating_sub(t) >= REASK_NS {
                self.rewinds += 1;
                self.asked = Some((at, now_ns));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn grants_wait_for_half_the_window_but_never_for_anything_else() {
        let g = Grant {
            receiver: 7,
            sender: 3,
            acked: 10,
            rewinds: 2,
            ready: true,
        };
        let one_more = Grant { acked: 11, ..g };
        let half = Grant {
            acked: 10 + (WINDOW / 2) as u64,
            ..g
        };
        assert!(!grant_now(&g, &one_more, true), "one delivery waits");
        assert!(grant_now(&g, &half, true), "half the window goes at once");
        assert!(
            grant_now(&g, &one_more, false),
            "a gap or duplicate goes at once"
        );
        assert!(grant_now(&g, &Grant { rewinds: 3, ..g }, true));
        assert!(grant_now(&g, &Grant { sender: 4, ..g }, true));
        assert!(grant_now(&g, &Grant { receiver: 8, ..g }, true));
        // Never more than half the window unacknowledged by grants alone, so a sender that
        // keeps sending never fills its window waiting for a heartbeat.
        const { assert!(WINDOW / 2 < WINDOW) };
    }

    #[test]
    fn the_heartbeat_slows_only_when_quiet_and_no_rewind_waits() {
        assert_eq!(heartbeat_ns(0, false), HEARTBEAT_NS);
        assert_eq!(heartbeat_ns(QUIET_AFTER_NS - 1, false), HEARTBEAT_NS);
        assert_eq!(heartbeat_ns(QUIET_AFTER_NS, false), QUIET_HEARTBEAT_NS);
        assert_eq!(heartbeat_ns(QUIET_AFTER_NS * 5, true), HEARTBEAT_NS);
        let mut r = Receiver::new(1);
        r.set_ready(0);
        assert!(r.rewind_pending(10 * MS), "asked at ready, nothing since");
        r.tick(300 * MS);
        r.tick(600 * MS);
        assert!(r.rewind_pending(700 * MS));
        assert!(
            !r.rewind_pending(QUIET_AFTER_NS + 10 * MS),
            "a second after the first ask it is quiet, the re-asks notwithstanding"
        );
        let h = Header {
            epoch: 5,
            seq: 1,
            oldest: 1,
        };
        assert_eq!(r.on_message(h, 20 * MS), Verdict::Deliver);
        r.delivered(1);
        assert!(!r.rewind_pending(30 * MS), "answered: the stream moved on");
    }

    /// A scripted link: what the sender put, in order, that the test delivers, loses, repeats
    /// or reorders; and a consumer that records what it got.
    struct Pair {
        tx: Sender<u32>,
        rx: Receiver,
        wire: VecDeque<(Header, u32)>,
        got: Vec<u32>,
        now: u64,
        /// Seqs the local bus refuses once (a full consumer).
        refuse_once: Vec<u64>,
    }

    impl Pair {
        fn new() -> Pair {
            let mut p = Pair {
                tx: Sender::new(11),
                rx: Receiver::new(101),
                wire: VecDeque::new(),
                got: Vec::new(),
                now: 1_000 * MS,
                refuse_once: Vec::new(),
            };
            p.rx.on_token(11, true, p.now);
            p.rx.set_ready(p.now);
            p.grant();
            p
        }
        fn grant(&mut self) {
            self.tx.on_grant(self.rx.grant(), self.now);
        }
        /// The producer offers `v`: sent if the window allows (resends first).
        fn offer(&mut self, v: u32) -> bool {
            self.flush_resends();
            if !self.tx.can_take() {
                return false;
            }
            let h = self.tx.push(v, self.now);
            self.wire.push_back((h, v));
            true
        }
        fn flush_resends(&mut self) {
            while let Some((h, v)) = self.tx.next_resend(self.now) {
                let v = *v;
                self.wire.push_back((h, v));
            }
        }
        /// Delivers everything on the wire, granting after each message.
        fn run(&mut self) {
            loop {
                self.flush_resends();
                let Some((h, v)) = self.wire.pop_front() else {
                    break;
                };
                self.now += MS;
                self.arrive(h, v);
                self.grant();
            }
        }
        fn arrive(&mut self, h: Header, v: u32) {
            if self.rx.on_message(h, self.now) == Verdict::Deliver {
                if let Some(i) = self.refuse_once.iter().position(|&s| s == h.seq) {
                    self.refuse_once.remove(i);
                    self.rx.undelivered(h.seq, self.now);
                } else {
                    self.got.push(v);
                    self.rx.delivered(h.seq);
                }
            }
        }
        /// Feeds `n` values through, running the link whenever the window is full.
        fn stream(&mut self, values: std::ops::Range<u32>) {
            for v in values {
                while !self.offer(v) {
                    self.run();
                }
            }
            self.run();
        }
    }

    #[test]
    fn in_order_with_a_window_of_four() {
        let mut p = Pair::new();
        for v in 0..4 {
            assert!(p.offer(v));
        }
        assert!(!p.offer(4), "the fifth waits for credit");
        p.stream(4..20);
        assert_eq!(p.got, (0..20).collect::<Vec<_>>());
        assert_eq!(p.tx.in_flight(), 0);
        assert_eq!((p.tx.resent, p.rx.duplicates), (0, 0));
    }

    #[test]
    fn a_cut_loses_the_window_in_flight_and_the_reconnect_resends_it() {
        let mut p = Pair::new();
        p.stream(0..10);
        for v in 10..14 {
            assert!(p.offer(v));
        }
        p.wire.clear(); // blackholed
        assert!(!p.offer(14), "window full, nothing acknowledged");
        // The session is made anew: the sender's token comes back.
        p.now += 1500 * MS;
        p.rx.on_token(11, false, p.now);
        p.rx.on_token(11, true, p.now);
        p.grant();
        p.stream(14..30);
        assert_eq!(
            p.got,
            (0..30).collect::<Vec<_>>(),
            "every value once, in order"
        );
        assert_eq!(p.tx.resent, 4);
    }

    #[test]
    fn a_gap_is_asked_for_again_and_a_lost_resend_again_on_the_heartbeat() {
        let mut p = Pair::new();
        for v in 0..3 {
            p.offer(v);
        }
        let _lost = p.wire.remove(1).expect("the second");
        let (h1, v1) = p.wire.pop_front().expect("first");
        p.arrive(h1, v1);
        p.grant();
        let (h3, v3) = p.wire.pop_front().expect("third");
        p.arrive(h3, v3); // early: everything from seq 2 is asked for
        p.grant();
        p.flush_resends();
        assert_eq!(p.wire.len(), 2, "seq 2 and 3 resent");
        p.wire.clear(); // ... and lost as well
        p.now += REASK_NS;
        p.rx.tick(p.now);
        p.grant();
        p.run();
        assert_eq!(p.got, vec![0, 1, 2]);
        assert_eq!(p.tx.resent, 4);
    }

    #[test]
    fn a_lost_tail_comes_again_when_the_session_is_made_anew() {
        let mut p = Pair::new();
        p.stream(0..3);
        p.offer(3);
        p.wire.clear();
        p.rx.tick(p.now + REASK_NS); // no rewind open: the tick asks nothing
        p.grant();
        assert!(p.tx.next_resend(p.now).is_none());
        p.rx.on_token(11, false, p.now);
        p.rx.on_token(11, true, p.now);
        p.grant();
        p.run();
        assert_eq!(p.got, vec![0, 1, 2, 3]);
    }

    #[test]
    fn duplicates_and_reordering_are_dropped_and_repaired() {
        let mut p = Pair::new();
        for v in 0..4 {
            p.offer(v);
        }
        let w: Vec<_> = p.wire.drain(..).collect();
        // Delivered out of order, the first twice.
        for i in [0, 2, 0, 1, 3] {
            p.now += MS;
            p.arrive(w[i].0, w[i].1);
        }
        p.grant();
        p.run();
        p.stream(4..8);
        assert_eq!(p.got, (0..8).collect::<Vec<_>>());
        assert!(p.rx.duplicates >= 1);
    }

    #[test]
    fn a_restarted_receiver_gets_everything_unacknowledged_at_once() {
        let mut p = Pair::new();
        p.stream(0..5);
        for v in 5..9 {
            p.offer(v);
        }
        // The receiving bridge is killed with 5..9 on the wire: they never arrive.
        p.wire.clear();
        p.rx = Receiver::new(202);
        p.rx.on_token(11, true, p.now);
        assert!(!p.offer(9));
        p.grant(); // not ready yet: nothing is sent
        assert!(p.wire.is_empty() && !p.tx.can_take());
        p.rx.set_ready(p.now);
        p.grant(); // a new receiver epoch: resend at once, no timer
        p.stream(9..12);
        assert_eq!(p.got, (0..12).collect::<Vec<_>>());
    }

    #[test]
    fn a_new_receiver_that_hears_a_newer_message_first_still_starts_at_the_oldest() {
        let mut p = Pair::new();
        p.stream(0..2);
        p.offer(2);
        p.offer(3);
        p.wire.clear(); // in flight to the old receiver, which dies
        p.rx = Receiver::new(303);
        p.rx.on_token(11, true, p.now);
        p.rx.set_ready(p.now);
        // The sender has not heard of the new receiver yet and sends one more.
        assert!(p.offer(4));
        p.run();
        assert_eq!(p.got, vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn what_the_local_bus_refused_is_never_acknowledged_and_comes_again() {
        let mut p = Pair::new();
        p.refuse_once = vec![3];
        p.stream(0..8);
        assert_eq!(p.got, (0..8).collect::<Vec<_>>());
        assert!(p.tx.resent >= 1);
    }

    #[test]
    fn a_second_sender_is_refused_while_the_first_lives_and_replaces_it_once_gone() {
        let mut p = Pair::new();
        p.stream(0..3);
        let mut other: Sender<u32> = Sender::new(22);
        other.on_grant(p.rx.grant(), p.now);
        p.rx.on_token(22, true, p.now);
        let h = other.push(99, p.now);
        assert_eq!(p.rx.on_message(h, p.now), Verdict::Refused);
        assert_eq!(p.rx.refused, 1);
        // The first sender's bridge dies: its token goes.
        p.rx.on_token(11, false, p.now);
        p.now += MS;
        assert_eq!(p.rx.on_message(h, p.now), Verdict::Deliver);
        p.rx.delivered(h.seq);
        assert_eq!(p.rx.grant().sender, 22);
        // And the first, were it to speak again, is now the stranger.
        let mut p2 = Sender::<u32>::new(11);
        p2.on_grant(p.rx.grant(), p.now);
        let stale = p2.push(7, p.now);
        assert_eq!(p.rx.on_message(stale, p.now), Verdict::Refused);
    }

    #[test]
    fn a_message_lost_without_any_sign_is_resent_once_overdue() {
        let mut p = Pair::new();
        p.stream(0..3);
        p.offer(3);
        p.wire.clear(); // vanished; no gap follows, no token bounces
        p.now += RTO_NS / 2;
        p.grant(); // a heartbeat: not yet overdue
        assert!(p.tx.next_resend(p.now).is_none());
        p.now += RTO_NS / 2;
        p.grant();
        p.run();
        assert_eq!(p.got, vec![0, 1, 2, 3]);
        assert_eq!(p.tx.resent, 1);
    }

    #[test]
    fn a_sender_restart_starts_a_new_epoch_from_one() {
        let mut p = Pair::new();
        p.stream(0..3);
        p.rx.on_token(11, false, p.now);
        p.tx = Sender::new(12);
        p.rx.on_token(12, true, p.now);
        p.grant();
        p.stream(3..6);
        assert_eq!(p.got, (0..6).collect::<Vec<_>>());
        assert_eq!(p.rx.grant().sender, 12);
        assert_eq!(p.rx.grant().acked, 3);
    }
}
