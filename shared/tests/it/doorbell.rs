//! A receiver asleep beside a [`Doorbell`] (`Receiver::sleep_until`): another thread's ring
//! wakes it with no deadline needed, and its producer still wakes it (and completes the
//! connect handshake) as the listener alone would.

use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use x2c_shared::bus::sweep::SweepOnDrop;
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
    let _sweep = SweepOnDrop(p.clone());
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
