//! A STOP always gets through: with 100 clients flooding the link as fast as the server lets
//! them (64 `PING`s a message, reconnecting when closed), every `STOP` the driver sends is
//! answered in order and handled within a bounded number of simulation ticks of the server
//! reading it (asserted on ticks; the wall-clock latency is printed), and the driver is never
//! closed. The flooders are held back and closed instead.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::{reply_within, send, server, sim_state};
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::connect_async;
use tokio_tungstenite::tungstenite::Message;

/// Flooders at once.
const FLOODERS: usize = 100;
/// STOPs the driver sends.
const STOPS: usize = 20;
/// The most ticks a driver's line or a STOP may wait: it is served in the loop round after the
/// one that read it, before that round's tick.
const MAX_DELAY_TICKS: u64 = 1;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_stop_of_the_driver_gets_through_a_flood_of_100_clients() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let (mut sim, mut driver) = s.page().await;
    let running = Arc::new(AtomicBool::new(true));
    let closed = Arc::new(AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for _ in 0..FLOODERS {
        let (addr, running, closed) = (s.addr, running.clone(), closed.clone());
        tasks.push(tokio::spawn(async move {
            let batch = "PING\n".repeat(64);
            while running.load(Ordering::Relaxed) {
                let Ok((ws, _)) = connect_async(format!("ws://{addr}/link")).await else {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                };
                let (mut tx, mut rx) = ws.split();
                // Replies are read (and thrown away) so that the flooder is not simply a client
                // that stops reading, which is dropped for that.
                let reader =
                    tokio::spawn(async move { while let Some(Ok(_)) = rx.next().await {} });
                while running.load(Ordering::Relaxed) {
                    if tx.send(Message::Text(batch.clone().into())).await.is_err() {
                        closed.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                }
                reader.abort();
            }
        }));
    }
    // Let the flood build up.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let mut latencies = Vec::new();
    for k in 0..STOPS {
        let sent = Instant::now();
        // A STOP, then a PING: both answered, in that order.
        send(&mut driver, "STOP\nPING\n").await;
        assert_eq!(
            reply_within(&mut driver, Duration::from_secs(10)).await,
            "OK STOP\n",
            "STOP {k}"
        );
        latencies.push(sent.elapsed());
        assert_eq!(
            reply_within(&mut driver, Duration::from_secs(10)).await,
            "OK PONG\n",
            "the PING after STOP {k}"
        );
        send(&mut driver, "START\n").await;
        let start = reply_within(&mut driver, Duration::from_secs(10)).await;
        assert!(
            start.starts_with("OK START") || start.starts_with("ERR"),
            "{start}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let state = sim_state(&mut sim).await;
    running.store(false, Ordering::Relaxed);
    for t in tasks {
        t.abort();
    }
    latencies.sort();
    println!(
        "{STOPS} STOPs through {FLOODERS} flooders: wall latency median {:?}, max {:?}; \
         {} flooder connections closed; driver's lines waited at most {} ticks, STOPs {}; \
         {} stalls",
        latencies[STOPS / 2],
        latencies[STOPS - 1],
        closed.load(Ordering::Relaxed),
        state["max_driver_delay_ticks"],
        state["max_stop_delay_ticks"],
        state["stalls"],
    );
    assert_eq!(state["driving"], true, "the driver lost control: {state}");
    assert!(
        closed.load(Ordering::Relaxed) > 0,
        "no flooder was closed: they were not held to the line rate"
    );
    assert!(
        state["max_stop_delay_ticks"].as_u64().unwrap() <= MAX_DELAY_TICKS,
        "{state}"
    );
    assert!(
        state["max_driver_delay_ticks"].as_u64().unwrap() <= MAX_DELAY_TICKS,
        "{state}"
    );
    // The driver is still connected and served.
    send(&mut driver, "PING\n").await;
    assert_eq!(
        reply_within(&mut driver, Duration::from_secs(5)).await,
        "OK PONG\n"
    );
}
