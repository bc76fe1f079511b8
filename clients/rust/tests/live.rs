//! The client against a live idf server (ignored by a plain `cargo test`: there is no server).
//! `tests/test_rust_client.py` starts the real server and runs them with
//! `IDF_ZENOH_RENDEZVOUS=<its rendezvous> cargo test --test live -- --ignored`.

use std::time::{Duration, Instant};

use idf_client::{Client, DistanceRequest, ErrorCode, ZenohOptions};

/// The Panda's ready pose, rad (inside every joint's limits).
const READY: [f64; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

/// A `configs` × `points` min + ∂Γ/∂q query: copies of the ready pose, points on a lattice in
/// the ±0.8 m cube.
fn request(configs: usize, points: usize) -> DistanceRequest {
    let q = READY.iter().copied().cycle().take(configs * 7).collect();
    let y = (0..points * 3)
        .map(|i| -0.8 + 1.6 * ((i * 7919) % 1000) as f64 / 1000.0)
        .collect();
    DistanceRequest::min(configs, 7, q, y).unwrap().with_gradients(true)
}

fn cancelled_count(client: &Client, server_id: &str) -> u64 {
    client
        .statuses(Duration::from_secs(2))
        .unwrap()
        .into_iter()
        .find(|s| s.server_id == server_id)
        .map(|s| s.requests_cancelled)
        .expect("the server's status")
}

#[test]
#[ignore = "needs a live idf server at IDF_ZENOH_RENDEZVOUS (tests/test_rust_client.py)"]
fn a_pending_query_dropped_unanswered_is_cancelled() {
    let client = Client::open(&ZenohOptions::default(), "idf", "panda").unwrap();
    assert_ne!(client.client_id(), 0);
    let server = client.wait_for_server(Duration::from_secs(60)).unwrap().server_id;
    let before = cancelled_count(&client, &server);
    // a small query first: answered, nothing cancelled by taking its reply
    let small = request(1, 4);
    let answer = client.send(&small, Duration::from_secs(30)).unwrap().wait().unwrap();
    assert_eq!(answer.distances.shape, vec![1, 9]);
    // a long one (tens of seconds of CPU), given up after 0.5 s by dropping it
    let long = request(2048, 1024);
    {
        let mut pending = client.send(&long, Duration::from_secs(120)).unwrap();
        assert!(
            pending.wait_for(Duration::from_millis(500)).is_none(),
            "answered within 0.5 s"
        );
    }
    let t0 = Instant::now();
    while cancelled_count(&client, &server) == before {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the dropped query was not cancelled"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(cancelled_count(&client, &server), before + 1);
    // the server serves on
    let again = client.query(&small, Duration::from_secs(30)).unwrap();
    assert_eq!(again.distances.data, answer.distances.data);
    // bad ids are refused before sending; a client without cancelling sends nothing
    assert_eq!(client.cancel(&[0]).unwrap_err().code, ErrorCode::InvalidArgument);
    let quiet = client.without_cancelling();
    assert_eq!(quiet.client_id(), 0);
    assert!(quiet.cancel(&[1, 2]).is_ok());
}
