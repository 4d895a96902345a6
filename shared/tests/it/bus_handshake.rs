//! The connect handshake of the bus (`bus::ProducerLink::handshake`): a lossless producer sends nothing until
//! its consumer has connected, in either start order, and two parties that each wait for the
//! other's consumer first (a request/acknowledge pair, as `x2c bench bus` is) cannot deadlock.
//!
//! Each party is a thread with its own `Bus` (its own iceoryx2 node, as a process has); ports
//! never cross threads. Every wait has a deadline, so a deadlock fails the test instead of
//! hanging it.

use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use x2c_shared::bus::sweep::SweepOnDrop;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;

const CONNECT: Duration = Duration::from_secs(10);
const N: u64 = 20;
const N_TWO_WAY: u64 = (x2c_shared::bus::limits::SMALL_BUFFER / 2) as u64;

fn pipeline(name: &str) -> String {
    format!("hs{name}{}", std::process::id())
}

fn open(p: &str, node: &str) -> Bus {
    Bus::open(p, node, DeliveryMode::Lossless, Duration::from_secs(5)).expect("bus")
}

/// Receives until `n` messages arrived, each wait bounded; returns them in order.
fn receive_all(rx: &x2c_shared::bus::Receiver<u64>, n: u64) -> Vec<u64> {
    let mut got = Vec::new();
    let deadline = std::time::Instant::now() + CONNECT;
    while (got.len() as u64) < n && std::time::Instant::now() < deadline {
        match rx.try_recv().expect("receive") {
            Some(v) => got.push(v),
            None => rx.wait(Duration::from_millis(100)),
        }
    }
    got
}

fn one_way(producer_first: bool, name: &str) {
    let p = pipeline(name);
    let _sweep = SweepOnDrop(p.clone());
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let p2 = p.clone();
    let consumer = thread::spawn(move || {
        if producer_first {
            // Wait until the producer is up and waiting for us.
            ready_rx.recv().expect("producer started");
        }
        let bus = open(&p2, "hs-consumer");
        let rx = bus
            .receiver::<u64>(&format!("x2c/{p2}/data"))
            .expect("receiver");
        receive_all(&rx, N)
    });
    if !producer_first {
        // Give the consumer's thread the head start, by a condition, not a sleep: its service
        // exists once its subscriber does.
        let probe = open(&p, "hs-probe");
        let deadline = std::time::Instant::now() + CONNECT;
        while std::time::Instant::now() < deadline
            && !iceoryx2_exists(&probe, &format!("x2c/{p}/data"))
        {
            thread::yield_now();
        }
    }
    let bus = open(&p, "hs-producer");
    let tx = bus.sender::<u64>(&format!("x2c/{p}/data")).expect("sender");
    let _ = ready_tx.send(());
    tx.wait_for_consumers(1, CONNECT)
        .expect("the consumer connected");
    for i in 0..N {
        tx.send(i).expect("send");
    }
    let got = consumer.join().expect("consumer thread");
    assert_eq!(
        got,
        (0..N).collect::<Vec<_>>(),
        "every message once, in order"
    );
    assert_eq!(tx.undelivered(), 0);
}

fn iceoryx2_exists(bus: &Bus, service: &str) -> bool {
    use iceoryx2::prelude::*;
    let Ok(name) = ServiceName::new(service) else {
        return false;
    };
    matches!(
        <x2c_shared::bus::Ipc as iceoryx2::service::Service>::does_exist(
            &name,
            bus.node().config(),
            MessagingPattern::PublishSubscribe,
        ),
        Ok(true)
    )
}

#[test]
fn producer_first_then_consumer() {
    one_way(true, "pf");
}

#[test]
fn consumer_first_then_producer() {
    one_way(false, "cf");
}

/// Both parties create a sender and a receiver, then each waits for the other's consumer
/// before it reads anything: the ack of each handshake can only come from a party that is
/// itself blocked in `wait_for_consumers`.
#[test]
fn a_two_way_pair_that_waits_first_on_both_sides_connects() {
    let p = pipeline("tw");
    let _sweep = SweepOnDrop(p.clone());
    let party = |me: &'static str, out: &'static str, inp: &'static str, p: String| {
        thread::spawn(move || {
            let bus = open(&p, me);
            let tx = bus
                .sender::<u64>(&format!("x2c/{p}/{out}"))
                .expect("sender");
            let rx = bus
                .receiver::<u64>(&format!("x2c/{p}/{inp}"))
                .expect("receiver");
            tx.wait_for_consumers(1, CONNECT)
                .unwrap_or_else(|e| panic!("{me}: {e}"));
            // Both send before either reads, so stay inside one consumer buffer (lossless
            // back-pressure would otherwise hold each party up on the other).
            for i in 0..N_TWO_WAY {
                tx.send(i).expect("send");
            }
            receive_all(&rx, N_TWO_WAY)
        })
    };
    let a = party("hs-a", "ping", "pong", p.clone());
    let b = party("hs-b", "pong", "ping", p);
    let (ga, gb) = (a.join().expect("a"), b.join().expect("b"));
    assert_eq!(ga, (0..N_TWO_WAY).collect::<Vec<_>>());
    assert_eq!(gb, (0..N_TWO_WAY).collect::<Vec<_>>());
}

/// `Sender::try_send_counted`, what the bridge's network callback delivers with: it never
/// waits. Lossless, with no consumer or a full one, it sends to nobody and says so (`None`),
/// without running into the bounded wait (which would count the message undelivered); what it
/// did send arrives whole and in order.
#[test]
fn a_send_that_may_not_wait_says_so_and_loses_nothing() {
    let p = pipeline("nowait");
    let _sweep = SweepOnDrop(p.clone());
    let service = format!("x2c/{p}/data");
    // A short bound: if the send waited, it would give up and count the message undelivered.
    let tx_bus = Bus::open(
        &p,
        "nw-producer",
        DeliveryMode::Lossless,
        Duration::from_millis(50),
    )
    .expect("bus");
    let tx = tx_bus.sender::<u64>(&service).expect("sender");
    assert_eq!(
        tx.try_send_counted(0).expect("send"),
        None,
        "no consumer yet"
    );
    let rx_bus = open(&p, "nw-consumer");
    let rx = rx_bus.receiver::<u64>(&service).expect("receiver");
    // One thread plays both sides: the consumer answers the handshake when it looks.
    let deadline = std::time::Instant::now() + CONNECT;
    while tx.wait_for_consumers(1, Duration::from_millis(10)).is_err() {
        assert!(
            std::time::Instant::now() < deadline,
            "the consumer never connected"
        );
        assert_eq!(rx.try_recv().expect("receive"), None);
    }
    let mut sent = 0u64;
    while sent < 10_000 {
        match tx.try_send_counted(sent + 1).expect("send") {
            Some(n) => {
                assert_eq!(n, 1);
                sent += 1;
            }
            None => break,
        }
    }
    assert_eq!(
        sent,
        x2c_shared::bus::limits::CONTROL_BUFFER as u64,
        "stopped at a full queue"
    );
    assert_eq!(
        tx.try_send_counted(sent + 1).expect("send"),
        None,
        "still full"
    );
    assert_eq!(
        tx.undelivered(),
        0,
        "a send that may not wait never waited out its bound"
    );
    assert_eq!(receive_all(&rx, sent), (1..=sent).collect::<Vec<_>>());
    assert_eq!(
        tx.try_send_counted(sent + 1).expect("send"),
        Some(1),
        "room again"
    );
    assert_eq!(receive_all(&rx, 1), vec![sent + 1]);
}

/// A consumer that joins a lossless producer whose history is full (a bridge restarted while
/// regress sends) wakes for it. iceoryx2 hands a new subscriber the history silently, on the
/// producer's next send; with a queue only as long as the history, that send found the queue
/// full and waited for room before its wake-up, and a consumer asleep on its listener slept
/// through it until the producer's bounded wait ran out (`limits::CONTROL_BUFFER`). Each round
/// a new consumer takes five messages; a sleep of `MISSED_NS` while the producer sends every
/// 3 ms is that missed wake-up. (Before the fix: 23 of 60 rounds, from round 25, once the
/// history was full.)
#[test]
fn a_new_consumer_of_a_producer_whose_history_is_full_wakes_for_it() {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Arc;
    const ROUNDS: usize = 50;
    /// Far past the producer's 3 ms pace, short of its 5 s bounded wait.
    const MISSED_NS: u64 = 3_000_000_000;
    let p = pipeline("relive");
    let _sweep = SweepOnDrop(p.clone());
    let service = format!("x2c/{p}/data");
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let (st, sn, s2, p2) = (stop.clone(), sent.clone(), service.clone(), p.clone());
    let producer = thread::spawn(move || {
        let bus = open(&p2, "relive-producer");
        let tx = bus.sender::<u64>(&s2).expect("sender");
        let mut v = 0;
        while !st.load(Ordering::Relaxed) {
            v += 1;
            let _ = tx.send(v);
            sn.store(v, Ordering::Relaxed);
            // Paces the producer like a stage at a few hundred hertz; nothing waits on it.
            thread::sleep(Duration::from_millis(3));
        }
    });
    let mut missed = None;
    'rounds: for round in 0..ROUNDS {
        let bus = open(&p, &format!("relive-consumer-{round}"));
        let rx = bus.replaying_receiver::<u64>(&service).expect("receiver");
        let mut got = 0;
        loop {
            while rx.try_recv().expect("receive").is_some() {
                got += 1;
            }
            if got >= 5 {
                break;
            }
            let t = x2c_shared::time::monotonic_ns();
            rx.sleep_until(None, Some(t + MISSED_NS));
            if x2c_shared::time::monotonic_ns() - t >= MISSED_NS {
                missed = Some((round, got, sent.load(Ordering::Relaxed)));
                break 'rounds;
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    producer.join().expect("producer thread");
    let total = sent.load(Ordering::Relaxed);
    assert_eq!(
        missed, None,
        "(round, messages taken, producer's messages so far) of a consumer that slept through \
         its producer"
    );
    println!("history replay: {ROUNDS} consumers joined a producer of {total} messages, none slept through it");
}
