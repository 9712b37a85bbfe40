//! A second, independent ROS 2 peer for tracker-homing's interop tests, on ZettaScale's
//! pure-Rust ROS 2 `hiroz` (formerly ros-z, which speaks rmw_zenoh_cpp's wire protocol).
//!
//! It speaks a subset of `ros2-peer`'s line protocol (see `tests/interop/README.md`): JSON
//! events on stdout, one per line (`ready`, `pose`, `tf`, `response`, `call_error`,
//! `published`, `command_error`, `pong`), commands on stdin (`call SERVICE [TIMEOUT_S]`,
//! `pose X Y Z QX QY QZ QW SEC NANOSEC`, `ping`, `quit`). hiroz's typed subscriptions hand over
//! the message only, so `attachment` is always null here.

use std::io::{BufRead, Write};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use hiroz::Builder;
use hiroz::context::{ZContext, ZContextBuilder};
use hiroz::qos::{QosDurability, QosHistory, QosProfile};
use hiroz_msgs::builtin_interfaces::Time;
use hiroz_msgs::geometry_msgs::{Point, Pose, PoseStamped, Quaternion};
use hiroz_msgs::std_msgs::Header;
use hiroz_msgs::std_srvs::TriggerRequest;
use hiroz_msgs::std_srvs::srv::Trigger;
use hiroz_msgs::tf2_msgs::TFMessage;
use serde_json::{Value, json};

#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Zenoh endpoint of the router to connect to (client mode).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    /// ROS domain id.
    #[arg(long, default_value_t = 0)]
    domain: usize,
    /// Subscribe geometry_msgs/msg/PoseStamped on this topic (repeatable).
    #[arg(long = "pose-topic", value_name = "TOPIC")]
    pose_topics: Vec<String>,
    /// Subscribe tf2_msgs/msg/TFMessage on /tf and on /tf_static (transient local).
    #[arg(long)]
    tf: bool,
    /// Declare a geometry_msgs/msg/PoseStamped publisher on this topic for `pose`.
    #[arg(long = "publish-pose", value_name = "TOPIC")]
    publish_pose: Option<String>,
    /// Node name.
    #[arg(long, default_value = "hiroz_peer")]
    node_name: String,
}

/// Prints one event as a line on stdout (the lock keeps lines whole).
fn emit(event: &Value) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{event}");
    let _ = out.flush();
}

fn stamp(t: &Time) -> Value {
    json!({"sec": t.sec, "nanosec": t.nanosec})
}

fn pose_event(topic: &str, m: &PoseStamped) -> Value {
    let (p, q) = (&m.pose.position, &m.pose.orientation);
    json!({
        "event": "pose",
        "topic": topic,
        "frame_id": m.header.frame_id,
        "stamp": stamp(&m.header.stamp),
        "position": {"x": p.x, "y": p.y, "z": p.z},
        "orientation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
        "attachment": null,
    })
}

fn tf_event(is_static: bool, m: &TFMessage) -> Value {
    let transforms: Vec<Value> = m
        .transforms
        .iter()
        .map(|t| {
            let (v, q) = (&t.transform.translation, &t.transform.rotation);
            json!({
                "parent": t.header.frame_id,
                "child": t.child_frame_id,
                "stamp": stamp(&t.header.stamp),
                "translation": {"x": v.x, "y": v.y, "z": v.z},
                "rotation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
            })
        })
        .collect();
    json!({"event": "tf", "static": is_static, "transforms": transforms, "attachment": null})
}

fn command_error(line: &str, error: &str) {
    emit(&json!({"event": "command_error", "line": line, "error": error}));
}

fn keep_last(depth: usize) -> QosProfile {
    QosProfile {
        history: QosHistory::from_depth(depth),
        ..QosProfile::default()
    }
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    let ctx = match ZContextBuilder::default()
        .with_mode("client")
        .with_connect_endpoints([args.connect.as_str()])
        .with_domain_id(args.domain)
        .keyexpr_format(hiroz_protocol::KeyExprFormat::RmwZenoh)
        .build()
    {
        Ok(ctx) => ctx,
        Err(e) => {
            eprintln!("hiroz-peer: cannot connect to {}: {e}", args.connect);
            return ExitCode::from(3);
        }
    };
    match run(ctx, args).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hiroz-peer: {e}");
            ExitCode::from(2)
        }
    }
}

async fn run(ctx: ZContext, args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let node = Arc::new(ctx.create_node(&args.node_name).build()?);
    let mut keep: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
    for topic in &args.pose_topics {
        let name = topic.clone();
        let sub = node
            .create_sub::<PoseStamped>(topic)
            .with_qos(keep_last(10))
            .build_with_callback(move |m: PoseStamped| emit(&pose_event(&name, &m)))?;
        keep.push(Box::new(sub));
    }
    if args.tf {
        let tf = node
            .create_sub::<TFMessage>("/tf")
            .with_qos(keep_last(100))
            .build_with_callback(|m: TFMessage| emit(&tf_event(false, &m)))?;
        keep.push(Box::new(tf));
        let static_qos = QosProfile {
            durability: QosDurability::TransientLocal,
            ..keep_last(1)
        };
        let tf_static = node
            .create_sub::<TFMessage>("/tf_static")
            .with_qos(static_qos)
            .build_with_callback(|m: TFMessage| emit(&tf_event(true, &m)))?;
        keep.push(Box::new(tf_static));
    }
    let publisher = match &args.publish_pose {
        Some(topic) => Some((
            topic.clone(),
            node.create_pub::<PoseStamped>(topic).with_qos(keep_last(10)).build()?,
        )),
        None => None,
    };
    emit(&json!({
        "event": "ready",
        "node": format!("/{}", args.node_name),
        "publishers": publisher.iter().map(|(t, _)| json!({"topic": t})).collect::<Vec<_>>(),
    }));

    let (lines_tx, mut lines) = tokio::sync::mpsc::unbounded_channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if lines_tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut calls = Vec::new();
    let mut published = 0u64;
    while let Some(line) = lines.recv().await {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["quit" | "exit"] => break,
            ["ping", rest @ ..] => emit(&json!({"event": "pong", "id": rest.join(" ")})),
            ["call", service, rest @ ..] => {
                let timeout = match rest {
                    [] => Some(10.0),
                    [t] => t.parse::<f64>().ok().filter(|t| *t >= 0.0 && t.is_finite()),
                    _ => None,
                };
                let Some(timeout) = timeout else {
                    command_error(&line, "expected `call SERVICE [TIMEOUT_S]`");
                    continue;
                };
                let node = Arc::clone(&node);
                let service = (*service).to_owned();
                calls.push(tokio::spawn(async move {
                    emit(&call(&node, &service, Duration::from_secs_f64(timeout)).await);
                }));
            }
            ["pose", numbers @ ..] => {
                let Some((topic, publisher)) = &publisher else {
                    command_error(&line, "`pose` needs --publish-pose TOPIC");
                    continue;
                };
                let Some(message) = pose_message(numbers) else {
                    command_error(&line, "expected `pose X Y Z QX QY QZ QW SEC NANOSEC`");
                    continue;
                };
                match publisher.publish(&message) {
                    Ok(()) => {
                        published += 1;
                        emit(&json!({"event": "published", "topic": topic, "count": published}));
                    }
                    Err(e) => command_error(&line, &e.to_string()),
                }
            }
            _ => command_error(&line, "expected `call`, `pose`, `ping` or `quit`"),
        }
    }
    for call in calls {
        let _ = call.await;
    }
    drop(keep);
    drop(publisher);
    Ok(())
}

fn pose_message(numbers: &[&str]) -> Option<PoseStamped> {
    let [x, y, z, qx, qy, qz, qw, sec, nanosec] = numbers else {
        return None;
    };
    let f = |s: &str| s.parse::<f64>().ok();
    Some(PoseStamped {
        header: Header {
            stamp: Time { sec: sec.parse().ok()?, nanosec: nanosec.parse().ok()? },
            frame_id: "mocap".into(),
        },
        pose: Pose {
            position: Point { x: f(x)?, y: f(y)?, z: f(z)? },
            orientation: Quaternion { x: f(qx)?, y: f(qy)?, z: f(qz)?, w: f(qw)? },
        },
    })
}

/// One Trigger call: waits for the answer up to `timeout`.
async fn call(node: &hiroz::node::ZNode, service: &str, timeout: Duration) -> Value {
    let start = Instant::now();
    let client = match node.create_client::<Trigger>(service).build() {
        Ok(c) => c,
        Err(e) => return call_error(service, "invalid", &e.to_string()),
    };
    match client.call_with_timeout(&TriggerRequest::default(), timeout).await {
        Ok(r) => json!({
            "event": "response",
            "service": service,
            "success": r.success,
            "message": r.message,
            "elapsed_s": start.elapsed().as_secs_f64(),
        }),
        Err(e) => call_error(service, "timeout", &e.to_string()),
    }
}

fn call_error(service: &str, reason: &str, error: &str) -> Value {
    json!({"event": "call_error", "service": service, "reason": reason, "error": error})
}
