//! A control request names the host of the stage it is for (`ControlRequest::target_host`):
//! pids collide across machines, so a stage refuses a request addressed to another host, and
//! acts on one for its own host or for none.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use x2c_shared::bus::sweep::SweepOnDrop;
use x2c_shared::bus::Bus;
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{ControlKind, ControlRequest, ControlResponse, Stage};

#[test]
fn a_stage_refuses_a_request_for_another_host_and_takes_its_own() {
    let p = format!("ch{}", std::process::id());
    let _sweep = SweepOnDrop(x2c_shared::config::domain(&p, Some("robot")));
    let open = |node: &str| {
        Bus::open_on(
            &p,
            Some("robot"),
            node,
            DeliveryMode::Lossless,
            Duration::from_secs(5),
        )
        .expect("bus")
    };
    let stop = Arc::new(AtomicBool::new(false));
    let acted = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let server = {
        let (stop, acted, p) = (stop.clone(), acted.clone(), p.clone());
        thread::spawn(move || {
            let bus = Bus::open_on(
                &p,
                Some("robot"),
                "ch-server",
                DeliveryMode::Lossless,
                Duration::from_secs(5),
            )
            .expect("bus");
            let server = bus.control_server(Stage::Warp).expect("server");
            // A client pokes the stage's input event after each request: sleep on it.
            let poked = bus.listener(&bus.names().frames()).expect("listener");
            let deadline = Instant::now() + Duration::from_secs(60);
            while !stop.load(Ordering::SeqCst) && Instant::now() < deadline {
                server
                    .serve(|_| {
                        acted.fetch_add(1, Ordering::SeqCst);
                        ControlResponse {
                            ok: 1,
                            state: 0,
                            pid: std::process::id(),
                            _reserved: 0,
                            last_seq: 0,
                        }
                    })
                    .expect("serve");
                let _ = poked.timed_wait(|_| {}, Duration::from_millis(50));
            }
        })
    };
    let bus = open("ch-client");
    let ask = |host: Option<&str>| {
        bus.control_request(
            Stage::Warp,
            ControlRequest::new(ControlKind::Ping, 0, 0).on_host(host),
            Duration::from_secs(20),
        )
        .expect("request")
        .expect("an answer")
    };
    let other = ask(Some("vision"));
    assert_eq!(other.ok, 0, "a request for host vision was taken on robot");
    assert_eq!(
        acted.load(Ordering::SeqCst),
        0,
        "the handler ran for another host"
    );
    assert_eq!(ask(Some("robot")).ok, 1);
    assert_eq!(ask(None).ok, 1);
    assert_eq!(acted.load(Ordering::SeqCst), 2);
    stop.store(true, Ordering::SeqCst);
    server.join().expect("server thread");
}
