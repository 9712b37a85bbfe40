//! Teach a point and watch homed poses of a tracker-homing service over Zenoh.
//!
//! ```text
//! tracker-homing-example teach --samples 50   # one teach; exit 0 ok, 1 error reply, 3 no reply
//! tracker-homing-example watch --count 5      # five homed poses; exit 3 if they stop coming
//! ```
//!
//! stdout carries the service's JSON only. No logger is installed, so Zenoh logs nothing; to
//! see its logs, install a `tracing` subscriber that writes to stderr.

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use zenoh::bytes::ZBytes;
use zenoh::query::ConsolidationMode;
use zenoh::{Config, Session, Wait};

#[derive(Parser)]
#[command(version, about)]
struct Args {
    /// `teach`: run one teach and print its reply; `watch`: print homed poses.
    #[arg(value_enum)]
    mode: Mode,
    /// Zenoh endpoint of the router (or of the service) to connect to.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    /// Key prefix of the service.
    #[arg(long, default_value = "tracker")]
    prefix: String,
    /// Tracker id.
    #[arg(long, default_value = "vive1")]
    tracker: String,
    /// Samples the teach averages (the service's `avg_samples` by default).
    #[arg(long)]
    samples: Option<u32>,
    /// Homed poses to print in `watch` mode.
    #[arg(long, default_value_t = 5)]
    count: usize,
    /// Seconds to wait for the teach reply, or for each homed pose.
    #[arg(long, default_value_t = 15.0)]
    timeout_s: f64,
}

#[derive(Clone, Copy, ValueEnum)]
enum Mode {
    Teach,
    Watch,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let Ok(timeout) = Duration::try_from_secs_f64(args.timeout_s) else {
        eprintln!("--timeout-s must be a non-negative number of seconds");
        return ExitCode::from(2);
    };
    // A client that connects to one endpoint and does not look for others.
    let mut config = Config::default();
    let settings = [
        ("mode", r#""client""#.to_owned()),
        ("connect/endpoints", format!(r#"["{}"]"#, args.connect)),
        ("scouting/multicast/enabled", "false".to_owned()),
    ];
    for (key, value) in settings {
        if let Err(e) = config.insert_json5(key, &value) {
            eprintln!("invalid {key} {value}: {e}");
            return ExitCode::from(2);
        }
    }
    let session = match zenoh::open(config).wait() {
        Ok(session) => session,
        Err(e) => {
            eprintln!("cannot connect to {}: {e}", args.connect);
            return ExitCode::from(3);
        }
    };
    let key = format!("{}/{}", args.prefix, args.tracker);
    let code = match args.mode {
        Mode::Teach => teach(&session, &format!("{key}/cmd/teach"), args.samples, timeout),
        Mode::Watch => watch(&session, &format!("{key}/homed"), args.count, timeout),
    };
    let code = code.unwrap_or_else(|e| {
        eprintln!("zenoh: {e}");
        3
    });
    session.close().wait().ok();
    ExitCode::from(code)
}

/// Runs one teach: prints every reply, then exits 0 for a single ok reply, 1 for a single error
/// reply and 3 for none or several (more than one service answering for this tracker).
fn teach(session: &Session, key: &str, samples: Option<u32>, timeout: Duration) -> zenoh::Result<u8> {
    let selector = match samples {
        Some(n) => format!("{key}?samples={n}"),
        None => key.to_owned(),
    };
    // ConsolidationMode::None delivers every reply, so a second service cannot hide.
    let replies = session
        .get(&selector)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .wait()?;
    let (mut ok, mut err) = (0, 0);
    while let Ok(reply) = replies.recv() {
        match reply.result() {
            Ok(sample) => {
                ok += 1;
                println!("{}", text(sample.payload()));
            }
            // Zenoh's own error reply when the query outlives its timeout (the service's
            // error replies are JSON objects).
            Err(e) if text(e.payload()) == "Timeout" => eprintln!("{selector}: timed out"),
            Err(e) => {
                err += 1;
                println!("{}", text(e.payload()));
            }
        }
    }
    Ok(match (ok, err) {
        (1, 0) => 0,
        (0, 1) => 1,
        (0, 0) => {
            eprintln!("no reply to {selector} within {timeout:?}");
            3
        }
        _ => {
            eprintln!("{} replies to {selector}: more than one service answers", ok + err);
            3
        }
    })
}

/// Prints `count` homed poses, one JSON object per line; 3 if one takes longer than `timeout`.
fn watch(session: &Session, key: &str, count: usize, timeout: Duration) -> zenoh::Result<u8> {
    let subscriber = session.declare_subscriber(key).wait()?;
    for _ in 0..count {
        match subscriber.recv_timeout(timeout)? {
            Some(sample) => println!("{}", text(sample.payload())),
            None => {
                eprintln!("no homed pose on {key} within {timeout:?}");
                return Ok(3);
            }
        }
    }
    Ok(0)
}

fn text(payload: &ZBytes) -> String {
    String::from_utf8_lossy(&payload.to_bytes()).into_owned()
}
