//! The client against the protocol's test vectors (`protocol/vectors/`, written by the Python
//! implementation): every message decodes and re-encodes to the same bytes, the client's own
//! distance queries encode to the vectors' bytes, and the replies check out — or fail with the
//! right error code when corrupted.

use std::path::{Path, PathBuf};
use std::time::Duration;

use idf_client::{check_reply, pb, DistanceRequest, ErrorCode, Mode, ZenohOptions};
use prost::Message;
use serde_json::Value;

fn vectors() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../protocol/vectors")
}

fn vector(name: &str) -> (Value, Vec<u8>) {
    let dir = vectors();
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap()).unwrap();
    (json, std::fs::read(dir.join(format!("{name}.bin"))).unwrap())
}

fn roundtrip<M: Message + Default>(bytes: &[u8], name: &str) {
    let m = M::decode(bytes).unwrap_or_else(|e| panic!("{name}: does not decode ({e})"));
    assert_eq!(m.encode_to_vec(), bytes, "{name}: re-encoding changes the bytes");
}

#[test]
fn every_vector_decodes_and_reencodes_to_the_same_bytes() {
    let mut seen = 0;
    for entry in std::fs::read_dir(vectors()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        let json: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let bytes = std::fs::read(path.with_extension("bin")).unwrap();
        match json["message"].as_str().unwrap() {
            "idf.v1.DistanceQuery" => roundtrip::<pb::DistanceQuery>(&bytes, &name),
            "idf.v1.DistanceReply" => roundtrip::<pb::DistanceReply>(&bytes, &name),
            "idf.v1.JointState" => roundtrip::<pb::JointState>(&bytes, &name),
            "idf.v1.JointCommand" => roundtrip::<pb::JointCommand>(&bytes, &name),
            "idf.v1.ObstacleSet" => roundtrip::<pb::ObstacleSet>(&bytes, &name),
            "idf.v1.Goal" => roundtrip::<pb::Goal>(&bytes, &name),
            "idf.v1.ServerStatus" => roundtrip::<pb::ServerStatus>(&bytes, &name),
            "idf.v1.SimControlRequest" => roundtrip::<pb::SimControlRequest>(&bytes, &name),
            "idf.v1.SimControlReply" => roundtrip::<pb::SimControlReply>(&bytes, &name),
            "idf.v1.EpisodeMetrics" => roundtrip::<pb::EpisodeMetrics>(&bytes, &name),
            "idf.v1.CancelQuery" => roundtrip::<pb::CancelQuery>(&bytes, &name),
            other => panic!("{name}: message {other} unknown to this test"),
        }
        seen += 1;
    }
    assert!(seen >= 20, "only {seen} vectors found");
}

fn values(t: &Value) -> Vec<f64> {
    t["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

fn shape(t: &Value) -> Vec<usize> {
    t["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect()
}

/// The query of a vector's content, built through the client's own API.
fn request_of(c: &Value) -> DistanceRequest {
    let mode = match c["mode"].as_str().unwrap() {
        "QUERY_MODE_PAIRS" => Mode::Pairs,
        "QUERY_MODE_GRID" => Mode::Grid,
        "QUERY_MODE_MIN" => Mode::Min,
        m => panic!("mode {m}"),
    };
    let qs = shape(&c["q"]);
    let mut req = DistanceRequest::new(mode, qs[0], qs[1], values(&c["q"]), values(&c["points"]))
        .unwrap()
        .with_gradients(c["gradients"].as_bool().unwrap_or(false))
        .with_fp64(c["q"]["datatype"] == "DATA_TYPE_FP64")
        .unwrap();
    if !c["radii"].is_null() {
        req = req.with_radii(values(&c["radii"])).unwrap();
    }
    if let Some(l) = c["links"].as_array() {
        req = req
            .with_links(l.iter().map(|v| v.as_u64().unwrap() as u32).collect())
            .unwrap();
    }
    if c["omit_argmin"].as_bool() == Some(true) {
        req = req.with_argmin(false).unwrap();
    }
    req
}

#[test]
fn the_client_encodes_the_query_vectors_byte_for_byte() {
    for name in [
        "distance_query_min",
        "distance_query_min_omit_argmin",
        "distance_query_pairs",
        "distance_query_grid",
    ] {
        let (json, bytes) = vector(name);
        let c = &json["content"];
        let req = request_of(c);
        let id = c["request_id"].as_u64().unwrap();
        let timeout = Duration::from_secs_f64(c["timeout_s"].as_f64().unwrap_or(0.0));
        assert_eq!(
            req.to_message_with_timeout(id, timeout).encode_to_vec(),
            bytes,
            "{name}"
        );
        if timeout.is_zero() {
            assert_eq!(req.to_message(id).encode_to_vec(), bytes, "{name}");
        }
    }
}

#[test]
fn reply_vectors_check_out_against_their_queries() {
    for (query, reply) in [
        ("distance_query_min", "distance_reply_min"),
        ("distance_query_grid", "distance_reply_grid"),
    ] {
        let (qj, _) = vector(query);
        let (rj, bytes) = vector(reply);
        let req = request_of(&qj["content"]);
        let msg = pb::DistanceReply::decode(bytes.as_slice()).unwrap();
        let ans = check_reply(&req, qj["content"]["request_id"].as_u64().unwrap(), &msg).unwrap();
        let c = &rj["content"];
        assert_eq!(ans.distances.shape, shape(&c["distances"]));
        assert_eq!(ans.distances.data, values(&c["distances"]));
        match &ans.gradients {
            Some(g) => {
                assert!(req.gradients);
                assert_eq!(g.shape, shape(&c["gradients"]));
                assert_eq!(g.data, values(&c["gradients"]));
            }
            None => assert!(!req.gradients && c["gradients"].is_null()),
        }
        if req.mode == Mode::Min {
            let a = ans.argmin.unwrap();
            let want: Vec<i64> = c["argmin"]["values"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_i64().unwrap())
                .collect();
            assert_eq!(a.data, want);
        }
    }
}

/// The MIN query vector as a request, and the reply vector `reply` decoded.
fn min_query_and(reply: &str) -> (DistanceRequest, pb::DistanceReply, Vec<u8>) {
    let (qj, _) = vector("distance_query_min");
    let (_, bytes) = vector(reply);
    let msg = pb::DistanceReply::decode(bytes.as_slice()).unwrap();
    (request_of(&qj["content"]), msg, bytes)
}

#[test]
fn an_error_reply_is_an_error_with_its_code() {
    let (req, msg, _) = min_query_and("distance_reply_error");
    let err = check_reply(&req, 11, &msg).unwrap_err();
    assert_eq!(err.code, ErrorCode::TooLarge);
    assert!(err.message.contains("limit"), "{err}");
}

#[test]
fn corrupted_replies_are_rejected_with_the_right_code() {
    let (req, good, bytes) = min_query_and("distance_reply_min");
    let code = |m: &pb::DistanceReply, id: u64| check_reply(&req, id, m).unwrap_err().code;
    // the reply vector changed by `corrupt`, answering request 7, fails with `want`
    let rejects = |corrupt: &dyn Fn(&mut pb::DistanceReply), want: ErrorCode| {
        let mut m = good.clone();
        corrupt(&mut m);
        assert_eq!(code(&m, 7), want);
    };
    assert!(check_reply(&req, 7, &good).is_ok());
    assert_eq!(code(&good, 8), ErrorCode::Internal); // another request's reply
    rejects(&|m| m.version = None, ErrorCode::Malformed); // a truncated payload loses its last field
    rejects(
        &|m| m.version = Some(pb::ProtocolVersion { major: 2, minor: 0 }),
        ErrorCode::UnsupportedVersion,
    );
    rejects(
        &|m| m.distances.as_mut().unwrap().shape = vec![3, 6],
        ErrorCode::Malformed,
    ); // 18 values, not (B = 2, K)
    rejects(
        &|m| {
            m.distances.as_mut().unwrap().raw_contents.pop();
        },
        ErrorCode::Malformed,
    );
    let nan = |m: &mut pb::DistanceReply| {
        m.distances.as_mut().unwrap().raw_contents[..4].copy_from_slice(&f32::NAN.to_le_bytes())
    };
    rejects(&nan, ErrorCode::NonFinite);
    rejects(&|m| m.gradients = None, ErrorCode::Malformed); // asked for
    let out_of_range = |m: &mut pb::DistanceReply| {
        m.argmin.as_mut().unwrap().raw_contents[..4].copy_from_slice(&3i32.to_le_bytes())
        // P = 3
    };
    rejects(&out_of_range, ErrorCode::Malformed);
    // SPEC §6.2: an error field is never OK; gradients iff asked for; argmin in MIN replies only
    rejects(
        &|m| {
            m.error = Some(pb::Error {
                code: ErrorCode::Ok as i32,
                message: String::new(),
            })
        },
        ErrorCode::Malformed,
    );
    let no_gradients = req.clone().with_gradients(false);
    assert_eq!(
        check_reply(&no_gradients, 7, &good).unwrap_err().code,
        ErrorCode::Malformed
    );
    let (gj, _) = vector("distance_query_grid");
    let (_, grid_bytes) = vector("distance_reply_grid");
    let grid_req = request_of(&gj["content"]);
    let grid_id = gj["content"]["request_id"].as_u64().unwrap();
    let mut grid = pb::DistanceReply::decode(grid_bytes.as_slice()).unwrap();
    assert!(check_reply(&grid_req, grid_id, &grid).is_ok());
    grid.argmin = good.argmin.clone();
    assert_eq!(
        check_reply(&grid_req, grid_id, &grid).unwrap_err().code,
        ErrorCode::Malformed
    );
    // a payload cut short: fails to parse, or parses without its version
    for cut in [bytes.len() - 1, bytes.len() / 2, 3] {
        match pb::DistanceReply::decode(&bytes[..cut]) {
            Err(_) => {}
            Ok(m) => assert_eq!(code(&m, 7), ErrorCode::Malformed, "cut at {cut}"),
        }
    }
}

#[test]
fn requests_are_checked_before_sending() {
    let q = vec![0.0; 7];
    let y = vec![0.5, 0.0, 0.5];
    let code = |r: idf_client::Result<DistanceRequest>| r.unwrap_err().code;
    let mut bad = q.clone();
    bad[3] = f64::NAN;
    assert_eq!(code(DistanceRequest::min(1, 7, bad, y.clone())), ErrorCode::NonFinite);
    assert_eq!(
        code(DistanceRequest::min(1, 7, q.clone(), vec![1e39, 0.0, 0.0])),
        ErrorCode::NonFinite
    );
    assert!(DistanceRequest::min(1, 7, q.clone(), vec![1e39, 0.0, 0.0]).is_err());
    assert_eq!(
        code(DistanceRequest::min(1, 7, q.clone(), vec![0.5, 0.0])),
        ErrorCode::InvalidArgument
    );
    assert_eq!(
        code(DistanceRequest::min(2, 7, q.clone(), y.clone())),
        ErrorCode::InvalidArgument
    );
    let pairs = DistanceRequest::new(Mode::Pairs, 1, 7, q.clone(), vec![0.5, 0.0, 0.5, 0.1, 0.1, 0.1]);
    assert_eq!(code(pairs), ErrorCode::InvalidArgument);
    let ok = DistanceRequest::min(1, 7, q.clone(), y.clone()).unwrap();
    assert_eq!(code(ok.clone().with_radii(vec![-0.1])), ErrorCode::InvalidArgument);
    assert_eq!(code(ok.clone().with_radii(vec![0.1, 0.2])), ErrorCode::InvalidArgument);
    assert_eq!(code(ok.clone().with_links(vec![2, 2])), ErrorCode::InvalidArgument);
    let grid = DistanceRequest::new(Mode::Grid, 1, 7, q, y).unwrap();
    assert_eq!(code(grid.with_argmin(false)), ErrorCode::InvalidArgument);
    // the fields are public: a shape edited after construction is refused, never a panic
    for shape in [vec![], vec![1], vec![2, 7], vec![1, 0]] {
        let mut edited = ok.clone();
        edited.q.shape = shape;
        assert_eq!(edited.check().unwrap_err().code, ErrorCode::InvalidArgument);
    }
    let mut edited = ok.clone();
    edited.points.shape = vec![3, 1];
    assert_eq!(edited.check().unwrap_err().code, ErrorCode::InvalidArgument);
    // FP64 carries what FP32 cannot
    assert!(ok.with_fp64(true).is_ok());
}

#[test]
fn the_zenoh_configuration_follows_the_spec() {
    let opts = ZenohOptions {
        rendezvous: Some("tcp/127.0.0.1:17999".into()),
        ..Default::default()
    };
    let c = opts.config().unwrap();
    let get = |k: &str| c.get_json(k).unwrap();
    assert_eq!(get("mode"), "\"peer\"");
    assert_eq!(get("scouting/multicast/enabled"), "false");
    assert_eq!(
        get("listen/endpoints"),
        r#"["tcp/127.0.0.1:17999#exit_on_failure=false","tcp/127.0.0.1:0"]"#
    );
    assert_eq!(get("connect/endpoints"), r#"["tcp/127.0.0.1:17999"]"#);
    let client = ZenohOptions {
        mode: Some("client".into()),
        rendezvous: Some(String::new()),
        connect: vec!["tcp/10.0.0.2:7447".into()],
        ..Default::default()
    };
    assert_eq!(
        client.config().unwrap().get_json("connect/endpoints").unwrap(),
        r#"["tcp/10.0.0.2:7447"]"#
    );
    let listening_client = ZenohOptions {
        mode: Some("client".into()),
        listen: vec!["tcp/0.0.0.0:7448".into()],
        ..Default::default()
    };
    assert_eq!(listening_client.config().unwrap_err().code, ErrorCode::InvalidArgument);
    assert!(ZenohOptions {
        mode: Some("router".into()),
        ..Default::default()
    }
    .config()
    .is_err());
}

#[test]
fn the_query_states_its_timeout_capped_at_a_day() {
    let (json, _) = vector("distance_query_min");
    let req = request_of(&json["content"]);
    assert_eq!(
        req.to_message_with_timeout(1, Duration::from_millis(250)).timeout_s,
        0.25
    );
    assert_eq!(req.to_message_with_timeout(1, Duration::MAX).timeout_s, 86_400.0);
    assert_eq!(req.to_message(1).timeout_s, 0.0);
}
