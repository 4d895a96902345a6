//! A receiver asleep beside a [`Doorbell`] (`Receiver::sleep_until`): another thread's ring
//! wakes it with no deadline needed, and its producer still wakes it (and completes the
//! connect handshake) as the listener alone would.

use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use x2c_shared::bus::{Bus, Doorbell, Woken};
use x2c_shared::config::DeliveryMode;
use x2c_shared::time::monotonic_ns;

/// Generous: only a missing wake-up reaches it.
const LIMIT_NS: u64 = 30_000_000_000;

fn open(p: &str, node: &str) -> Bus {
    Bus::open(p, node, DeliveryMode::Lossless, Duration::from_secs(5)).expect("bus")
}

#[test]
fn a_ring_from_another_thread_wakes_a_sleeping_receiver_and_its_producer_still_does() {
    let p = format!("bell{}", std::process::id());
    let service = format!("x2c/{p}/data");
    let bell = Doorbell::new().expect("eventfd");
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (woken_tx, woken_rx) = mpsc::channel::<Woken>();
    let (b, p2, s2) = (bell.clone(), p.clone(), service.clone());
    let consumer = thread::spawn(move || {
        let bus = open(&p2, "bell-consumer");
        let rx = bus.receiver::<u64>(&s2).expect("receiver");
        ready_tx.send(()).expect("ready");
        // Asleep with nothing to wake it but the bell (the deadline is only the test's bound).
        let woken = rx.sleep_until(Some(&b), Some(monotonic_ns() + LIMIT_NS));
        woken_tx.send(woken).expect("woken");
        // Then the producer: its hello, then its message.
        let deadline = monotonic_ns() + LIMIT_NS;
        let mut wakes = Vec::new();
        while monotonic_ns() < deadline {
            if let Some(v) = rx.try_recv().expect("receive") {
                return (v, wakes);
            }
            wakes.push(rx.sleep_until(Some(&b), Some(deadline)));
        }
        (u64::MAX, wakes)
    });
    ready_rx.recv().expect("the consumer started");
    bell.ring();
    assert_eq!(woken_rx.recv().expect("woken"), Woken::Bell);

    let bus = open(&p, "bell-producer");
    let tx = bus.sender::<u64>(&service).expect("sender");
    tx.wait_for_consumers(1, Duration::from_secs(30))
        .expect("the sleeping consumer answered the handshake");
    tx.send(7).expect("send");
    let (v, wakes) = consumer.join().expect("consumer thread");
    assert_eq!(v, 7, "the message, woken by the producer");
    assert!(
        wakes.iter().all(|w| *w == Woken::ListenerOrDeadline),
        "nobody rang the bell again: {wakes:?}"
    );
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
    let p = format!("relive{}", std::process::id());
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
            let t = monotonic_ns();
            rx.sleep_until(None, Some(t + MISSED_NS));
            if monotonic_ns() - t >= MISSED_NS {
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
