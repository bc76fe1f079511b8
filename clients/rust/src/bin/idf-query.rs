//! `idf-query`: one distance query (or a timed series of them) to an idf server, from Rust.
//!
//!     idf-query --input query.json                      # the answer as JSON on stdout
//!     idf-query --q 0,-0.785,0,-2.356,0,1.571,0.785 --points 1000 --gradients --repeat 2000 --warmup 200
//!                                                       # round-trip p50 / p99 (ms) as JSON
//!
//! The input file: {"mode": "min"|"pairs"|"grid", "q": [[rad × dof], …], "points": [[x, y, z], …],
//! "radii": [m, …] (optional), "gradients": bool, "links": [k, …] (optional), "argmin": bool,
//! "fp64": bool}. Without --input: the configuration --q (rad, comma separated; --configs B copies
//! of it) and P points drawn at random (--seed) in the ±0.8 m cube. Zenoh flags as every idf
//! program: --mode, --connect, --listen, --rendezvous, --no-rendezvous. `--cancel-after SECONDS`:
//! give up on the (single) query after that long and cancel it (protocol 1.4): the server stops
//! computing it and answers CANCELLED (exit status 3).

use std::process::ExitCode;
use std::time::{Duration, Instant};

use idf_client::{Client, DistanceAnswer, DistanceRequest, Error, ErrorCode, Mode, ZenohOptions};
use serde_json::{json, Value};

struct Args {
    zenoh: ZenohOptions,
    namespace: String,
    robot: String,
    server: Option<String>,
    input: Option<String>,
    mode: Mode,
    q: Option<Vec<f64>>,
    configs: usize,
    points: usize,
    seed: u64,
    gradients: bool,
    fp64: bool,
    repeat: usize,
    warmup: usize,
    timeout: Duration,
    wait: Duration,
    cancel_after: Option<Duration>,
}

fn usage() -> &'static str {
    "usage: idf-query [--input FILE | --q Q1,…,Qdof [--configs B] --points P [--query-mode min|pairs|grid] [--seed S]]\n\
     \x20                [--gradients] [--fp64] [--repeat N --warmup W] [--timeout SECONDS] [--wait SECONDS] [--cancel-after SECONDS] [--namespace NS] [--robot NAME]\n\
     \x20                [--server ID] [--mode peer|client] [--connect EP]… [--listen EP]… [--rendezvous EP | --no-rendezvous]"
}

fn parse() -> Result<Args, Error> {
    let bad = |m: String| Error::new(ErrorCode::InvalidArgument, m);
    let mut a = Args {
        zenoh: ZenohOptions::default(),
        namespace: "idf".into(),
        robot: "panda".into(),
        server: None,
        input: None,
        mode: Mode::Min,
        q: None,
        configs: 1,
        points: 1000,
        seed: 0,
        gradients: false,
        fp64: false,
        repeat: 0,
        warmup: 0,
        timeout: Duration::from_secs(1),
        wait: Duration::from_secs(30),
        cancel_after: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = |name: &str| it.next().ok_or_else(|| bad(format!("{name}: expects a value")));
        let number = |name: &str, v: String| {
            v.parse::<u64>()
                .map_err(|_| bad(format!("{name}: expected an integer, got {v:?}")))
        };
        match flag.as_str() {
            "--input" => a.input = Some(value("--input")?),
            "--query-mode" => a.mode = Mode::parse(&value("--query-mode")?)?,
            "--configs" => a.configs = number("--configs", value("--configs")?)? as usize,
            "--points" => a.points = number("--points", value("--points")?)? as usize,
            "--q" => {
                let v = value("--q")?;
                let q = v
                    .split(',')
                    .map(|x| {
                        x.trim()
                            .parse::<f64>()
                            .map_err(|_| bad(format!("--q: {x:?} is not a number (rad)")))
                    })
                    .collect::<Result<Vec<f64>, Error>>()?;
                a.q = Some(q);
            }
            "--seed" => a.seed = number("--seed", value("--seed")?)?,
            "--repeat" => a.repeat = number("--repeat", value("--repeat")?)? as usize,
            "--warmup" => a.warmup = number("--warmup", value("--warmup")?)? as usize,
            "--gradients" => a.gradients = true,
            "--fp64" => a.fp64 = true,
            "--timeout" => a.timeout = seconds("--timeout", value("--timeout")?, false)?,
            "--wait" => a.wait = seconds("--wait", value("--wait")?, true)?,
            "--cancel-after" => a.cancel_after = Some(seconds("--cancel-after", value("--cancel-after")?, true)?),
            "--namespace" => a.namespace = value("--namespace")?,
            "--robot" => a.robot = value("--robot")?,
            "--server" => a.server = Some(value("--server")?),
            "--mode" => a.zenoh.mode = Some(value("--mode")?),
            "--connect" => a.zenoh.connect.push(value("--connect")?),
            "--listen" => a.zenoh.listen.push(value("--listen")?),
            "--rendezvous" => a.zenoh.rendezvous = Some(value("--rendezvous")?),
            "--no-rendezvous" => a.zenoh.rendezvous = Some(String::new()),
            "-h" | "--help" => {
                println!("{}", usage());
                std::process::exit(0);
            }
            other => return Err(bad(format!("unknown argument {other:?}\n{}", usage()))),
        }
    }
    if a.cancel_after.is_some() && a.repeat > 0 {
        return Err(bad(
            "--cancel-after gives up on a single query: not with --repeat".into()
        ));
    }
    Ok(a)
}

/// A flag's duration: `v` seconds, below an hour, above 0 (or from 0 with `zero_ok`).
fn seconds(name: &str, v: String, zero_ok: bool) -> Result<Duration, Error> {
    let bad = |m: String| Error::new(ErrorCode::InvalidArgument, m);
    let s: f64 = v
        .parse()
        .map_err(|_| bad(format!("{name}: expected seconds, got {v:?}")))?;
    let low_ok = if zero_ok { s >= 0.0 } else { s > 0.0 };
    if !(low_ok && s < 3600.0) {
        let op = if zero_ok { "≤" } else { "<" };
        return Err(bad(format!("{name}: expected 0 {op} seconds < 3600, got {s}")));
    }
    Ok(Duration::from_secs_f64(s))
}

/// A splitmix64 stream: uniform draws without a dependency.
struct Draws(u64);

impl Draws {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^= z >> 31;
        lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn rows(v: &Value, name: &str, width: Option<usize>) -> Result<(usize, usize, Vec<f64>), Error> {
    let bad = |m: String| Error::new(ErrorCode::InvalidArgument, m);
    let rows = v
        .as_array()
        .ok_or_else(|| bad(format!("{name}: expected a list of rows")))?;
    let w = width
        .or_else(|| rows.first().and_then(|r| r.as_array()).map(|r| r.len()))
        .unwrap_or(0);
    let mut out = Vec::with_capacity(rows.len() * w);
    for (i, r) in rows.iter().enumerate() {
        let r = r
            .as_array()
            .filter(|r| r.len() == w)
            .ok_or_else(|| bad(format!("{name}[{i}]: expected {w} numbers")))?;
        for x in r {
            out.push(
                x.as_f64()
                    .ok_or_else(|| bad(format!("{name}[{i}]: {x} is not a number")))?,
            );
        }
    }
    Ok((rows.len(), w, out))
}

fn request(a: &Args) -> Result<DistanceRequest, Error> {
    let bad = |m: String| Error::new(ErrorCode::InvalidArgument, m);
    let Some(path) = &a.input else {
        let q0 =
            a.q.as_ref()
                .ok_or_else(|| bad(format!("give --input FILE or --q (a configuration)\n{}", usage())))?;
        // SPEC §9: B and P are at most 65 536; refuse more before allocating (a wrapped product
        // or a terabyte allocation otherwise)
        const MAX_ROWS: usize = 65_536;
        if a.configs == 0 || a.configs > MAX_ROWS || a.points == 0 || a.points > MAX_ROWS {
            return Err(bad(format!(
                "--configs {} / --points {}: expected 1 ..= {MAX_ROWS} each",
                a.configs, a.points
            )));
        }
        let q = q0.iter().copied().cycle().take(a.configs * q0.len()).collect();
        let mut d = Draws(a.seed);
        let y = (0..a.points * 3).map(|_| d.uniform(-0.8, 0.8)).collect();
        return DistanceRequest::new(a.mode, a.configs, q0.len(), q, y)?
            .with_gradients(a.gradients)
            .with_fp64(a.fp64);
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(format!("--input {path}: {e}")))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("--input {path}: not JSON ({e})")))?;
    let mode = Mode::parse(v.get("mode").and_then(Value::as_str).unwrap_or("min"))?;
    let (b, dof, q) = rows(v.get("q").unwrap_or(&Value::Null), "q", None)?;
    let (_, _, y) = rows(v.get("points").unwrap_or(&Value::Null), "points", Some(3))?;
    let mut req = DistanceRequest::new(mode, b, dof, q, y)?
        .with_gradients(v.get("gradients").and_then(Value::as_bool).unwrap_or(a.gradients));
    if let Some(r) = v.get("radii").filter(|r| !r.is_null()) {
        let r = r.as_array().ok_or_else(|| bad("radii: expected a list".into()))?;
        req = req.with_radii(r.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())?;
    }
    if let Some(l) = v.get("links").and_then(Value::as_array) {
        let links = l
            .iter()
            .map(|x| {
                x.as_u64()
                    .and_then(|k| u32::try_from(k).ok())
                    .ok_or_else(|| bad(format!("links: {x} is not an index")))
            })
            .collect::<Result<Vec<u32>, Error>>()?;
        req = req.with_links(links)?;
    }
    if let Some(on) = v.get("argmin").and_then(Value::as_bool) {
        req = req.with_argmin(on)?;
    }
    req.with_fp64(v.get("fp64").and_then(Value::as_bool).unwrap_or(a.fp64))
}

fn answer_json(ans: &DistanceAnswer) -> Value {
    json!({
        "request_id": ans.request_id,
        "distances": {"shape": ans.distances.shape, "values": ans.distances.data},
        "gradients": ans.gradients.as_ref().map(|g| json!({"shape": g.shape, "values": g.data})),
        "argmin": ans.argmin.as_ref().map(|a| json!({"shape": a.shape, "values": a.data})),
        "compute_time_s": ans.compute_time_s,
        "model_id": ans.model_id,
        "server_id": ans.server_id,
    })
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    // linear interpolation between closest ranks (numpy's default)
    let x = p / 100.0 * (sorted.len() - 1) as f64;
    let (i, f) = (x.floor() as usize, x - x.floor());
    sorted[i] + f * (sorted[(i + 1).min(sorted.len() - 1)] - sorted[i])
}

fn run() -> Result<(), Error> {
    let a = parse()?;
    let req = request(&a)?;
    let mut client = Client::open(&a.zenoh, &a.namespace, &a.robot)?;
    if let Some(s) = &a.server {
        client = client.with_server(s)?;
    }
    // services start in any order: wait for a ready server first
    let status = client.wait_for_server(a.wait)?;
    if a.repeat == 0 {
        let mut pending = client.send(&req, a.timeout)?;
        let answer = match a.cancel_after {
            None => pending.wait(),
            // give up after that long (SPEC §7.1 "Cancelling"): the server stops computing it, and
            // its reply is CANCELLED — or the answer, if that came first
            Some(patience) => pending.wait_for(patience).unwrap_or_else(|| {
                pending.cancel()?;
                eprintln!(
                    "idf-query: cancelled request {} after {patience:?}",
                    pending.request_id()
                );
                pending.wait()
            }),
        };
        println!("{}", answer_json(&answer?));
        return Ok(());
    }
    for _ in 0..a.warmup {
        client.query(&req, a.timeout)?;
    }
    let mut ms = Vec::with_capacity(a.repeat);
    let mut compute = Vec::with_capacity(a.repeat);
    for _ in 0..a.repeat {
        let t = Instant::now();
        let ans = client.query(&req, a.timeout)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        compute.push(ans.compute_time_s * 1e3);
    }
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    ms.sort_by(f64::total_cmp);
    compute.sort_by(f64::total_cmp);
    let row = json!({
        "impl": "rust-client",
        "mode": format!("{:?}", a.mode).to_lowercase(),
        "configs": req.configs(),
        "points": req.n_points(),
        "gradients": req.gradients,
        "queries": a.repeat,
        "server_id": status.server_id,
        "server_device": status.device,
        "p50_ms": percentile(&ms, 50.0),
        "p99_ms": percentile(&ms, 99.0),
        "mean_ms": mean,
        "server_compute_p50_ms": percentile(&compute, 50.0),
    });
    println!("{row}");
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("idf-query: {e}");
            ExitCode::from(match e.code {
                ErrorCode::InvalidArgument | ErrorCode::NonFinite => 2,
                ErrorCode::Cancelled => 3,
                _ => 1,
            })
        }
    }
}
