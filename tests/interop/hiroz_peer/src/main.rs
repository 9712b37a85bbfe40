//! A second, independent ROS 2 peer for tracker-homing's interop tests, on ZettaScale's
//! pure-Rust ROS 2 `hiroz` 0.2.1 (formerly ros-z, which speaks rmw_zenoh_cpp's protocol).
//!
//! It speaks a subset of `ros2-peer`'s line protocol (see `tests/interop/README.md`): JSON
//! events on stdout, one per line (`ready`, `pose`, `tf`, `response`, `call_error`,
//! `published`, `command_error`, `pong`), commands on stdin (`call SERVICE [TIMEOUT_S]`,
//! `call-rosidl SERVICE [TIMEOUT_S]`, `pose X Y Z QX QY QZ QW SEC NANOSEC`, `ping [ID]`,
//! `quit`). Every entity is hiroz's own: key expressions, liveliness tokens, QoS, type hashes,
//! CDR and attachments are what hiroz makes of them, so that the tests compare the service
//! with a second implementation. The one exception is `call-rosidl`: hiroz's client with a
//! Trigger request body laid out as rosidl does (see [`RosidlTriggerRequest`]).

use std::collections::HashMap;
use std::io::{BufRead, Write};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use byteorder::ByteOrder;
use clap::Parser;
use hiroz::attachment::Attachment;
use hiroz::context::{ZContext, ZContextBuilder};
use hiroz::entity::EndpointKind;
use hiroz::entity::TypeInfo;
use hiroz::msg::{ZMessage, ZService};
use hiroz::node::ZNode;
use hiroz::qos::{QosDurability, QosHistory, QosProfile};
use hiroz::service::ZClient;
use hiroz::{Builder, MessageTypeInfo, ServiceTypeInfo, WithTypeInfo};
use hiroz_cdr::{CdrBuffer, CdrDeserialize, CdrReader, CdrSerialize, CdrSerializedSize, CdrWriter};
use hiroz_msgs::builtin_interfaces::Time;
use hiroz_msgs::geometry_msgs::{Point, Pose, PoseStamped, Quaternion};
use hiroz_msgs::std_msgs::Header;
use hiroz_msgs::std_srvs::srv::Trigger;
use hiroz_msgs::std_srvs::{TriggerRequest, TriggerResponse};
use hiroz_msgs::tf2_msgs::TFMessage;
use serde_json::{Value, json};
use tokio::time::Instant;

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

type Error = Box<dyn std::error::Error + Send + Sync>;

/// `std_srvs/srv/Trigger`'s request as rosidl lays it out: an empty struct carries one
/// placeholder byte, `structure_needs_at_least_one_member`, so its CDR is `00 01 00 00 00`.
/// hiroz 0.2.1 counts that member in the type hash but its generated `TriggerRequest` has no
/// field, so hiroz sends the 4-byte CDR header alone.
#[derive(Debug, Default, Clone, Copy)]
struct RosidlTriggerRequest {
    structure_needs_at_least_one_member: u8,
}

impl CdrSerialize for RosidlTriggerRequest {
    fn cdr_serialize<BO: ByteOrder, B: CdrBuffer>(&self, writer: &mut CdrWriter<'_, BO, B>) {
        self.structure_needs_at_least_one_member
            .cdr_serialize(writer);
    }
}

impl CdrDeserialize for RosidlTriggerRequest {
    fn cdr_deserialize<BO: ByteOrder>(reader: &mut CdrReader<'_, BO>) -> hiroz_cdr::Result<Self> {
        let structure_needs_at_least_one_member = u8::cdr_deserialize(reader)?;
        Ok(Self {
            structure_needs_at_least_one_member,
        })
    }
}

impl CdrSerializedSize for RosidlTriggerRequest {
    fn cdr_serialized_size(&self, current_alignment: usize) -> usize {
        self.structure_needs_at_least_one_member
            .cdr_serialized_size(current_alignment)
    }
}

/// `std_srvs/srv/Trigger` with [`RosidlTriggerRequest`]: hiroz's type name and hash.
struct RosidlTrigger;

impl ZService for RosidlTrigger {
    type Request = RosidlTriggerRequest;
    type Response = TriggerResponse;
}

impl ServiceTypeInfo for RosidlTrigger {
    fn service_type_info() -> TypeInfo {
        <Trigger as ServiceTypeInfo>::service_type_info()
    }
}

/// The CDR of a request as hiroz serializes it, in hex.
fn hex_cdr<T: ZMessage>(request: &T) -> String {
    request
        .serialize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The Trigger clients of the peer, declared on first use: hiroz's own and the rosidl form.
#[derive(Default)]
struct Clients {
    hiroz: HashMap<String, Arc<ZClient<Trigger>>>,
    rosidl: HashMap<String, Arc<ZClient<RosidlTrigger>>>,
}

/// Prints one event as a line on stdout (the lock keeps lines whole; a closed stdout is
/// ignored).
fn emit(event: &Value) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{event}");
    let _ = out.flush();
}

fn stamp(t: &Time) -> Value {
    json!({"sec": t.sec, "nanosec": t.nanosec})
}

/// A sample's rmw_zenoh attachment as hiroz decodes it; null when missing or not decodable.
fn attachment(sample: &zenoh::sample::Sample) -> Value {
    let Some(bytes) = sample.attachment() else {
        return Value::Null;
    };
    match Attachment::try_from(bytes) {
        Ok(a) => json!({
            "sequence_number": a.sequence_number,
            "source_timestamp": a.source_timestamp,
            "source_gid": a.source_gid.iter().map(|b| format!("{b:02x}")).collect::<String>(),
        }),
        Err(_) => Value::Null,
    }
}

fn pose_event(topic: &str, m: &PoseStamped, attachment: Value) -> Value {
    let (p, q) = (&m.pose.position, &m.pose.orientation);
    json!({
        "event": "pose",
        "topic": topic,
        "frame_id": m.header.frame_id,
        "stamp": stamp(&m.header.stamp),
        "position": {"x": p.x, "y": p.y, "z": p.z},
        "orientation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
        "attachment": attachment,
    })
}

fn tf_event(is_static: bool, m: &TFMessage, attachment: Value) -> Value {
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
    json!({"event": "tf", "static": is_static, "transforms": transforms, "attachment": attachment})
}

fn command_error(line: &str, error: &str) {
    emit(&json!({"event": "command_error", "line": line, "error": error}));
}

fn call_error(service: &str, reason: &str, error: &str) -> Value {
    json!({"event": "call_error", "service": service, "reason": reason, "error": error})
}

/// Reliable, volatile, keep last `depth` (rclcpp's default with that depth).
fn keep_last(depth: usize) -> QosProfile {
    QosProfile {
        history: QosHistory::from_depth(depth),
        ..QosProfile::default()
    }
}

/// Declares a subscription through hiroz's queue (which keeps the whole sample, attachment
/// included) and a task that prints each sample as `event(message, attachment)`.
fn subscribe<T, F>(node: &ZNode, topic: &str, qos: QosProfile, event: F) -> Result<(), Error>
where
    T: ZMessage + WithTypeInfo,
    T::Serdes:
        for<'a> hiroz::msg::ZDeserializer<Output = T, Input<'a> = &'a [u8]> + Send + Sync + 'static,
    F: Fn(&T, Value) -> Value + Send + 'static,
{
    let sub = node.create_sub::<T>(topic).with_qos(qos).build()?;
    tokio::spawn(async move {
        while let Ok(sample) = sub.async_recv_serialized().await {
            let payload = sample.payload().to_bytes();
            match T::deserialize(&payload[..]) {
                Ok(message) => emit(&event(&message, attachment(&sample))),
                Err(e) => emit(&json!({"event": "decode_error", "error": e.to_string()})),
            }
        }
    });
    Ok(())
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

async fn run(ctx: ZContext, args: Args) -> Result<(), Error> {
    let node = Arc::new(ctx.create_node(&args.node_name).build()?);
    let mut subscriptions = Vec::new();
    for topic in &args.pose_topics {
        let name = topic.clone();
        subscribe::<PoseStamped, _>(&node, topic, keep_last(10), move |m, a| {
            pose_event(&name, m, a)
        })?;
        subscriptions.push(json!({"topic": topic}));
    }
    if args.tf {
        subscribe::<TFMessage, _>(&node, "/tf", keep_last(100), |m, a| tf_event(false, m, a))?;
        let static_qos = QosProfile {
            durability: QosDurability::TransientLocal,
            ..keep_last(1)
        };
        subscribe::<TFMessage, _>(&node, "/tf_static", static_qos, |m, a| tf_event(true, m, a))?;
        subscriptions.extend([json!({"topic": "/tf"}), json!({"topic": "/tf_static"})]);
    }
    let publisher = match &args.publish_pose {
        Some(topic) => Some((
            topic.clone(),
            node.create_pub::<PoseStamped>(topic)
                .with_qos(keep_last(10))
                .build()?,
        )),
        None => None,
    };
    let types = [
        <PoseStamped as MessageTypeInfo>::type_info(),
        <TFMessage as MessageTypeInfo>::type_info(),
        <Trigger as ServiceTypeInfo>::service_type_info(),
    ];
    emit(&json!({
        "event": "ready",
        "zid": ctx.graph().zid.to_string(),
        "domain": ctx.domain_id(),
        "node": format!("/{}", args.node_name),
        "subscriptions": subscriptions,
        "publishers": publisher.iter().map(|(t, _)| json!({"topic": t})).collect::<Vec<_>>(),
        "types": types.iter().map(|t| (t.name.clone(), json!(t.hash.to_rihs_string())))
            .collect::<serde_json::Map<_, _>>(),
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
    let mut clients = Clients::default();
    let mut calls = Vec::new();
    let mut published = 0u64;
    while let Some(line) = lines.recv().await {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["quit" | "exit"] => break,
            ["ping", rest @ ..] => emit(&json!({"event": "pong", "id": rest.join(" ")})),
            [verb @ ("call" | "call-rosidl"), service, rest @ ..] => {
                let timeout = match rest {
                    [] => Some(10.0),
                    [t] => t.parse::<f64>().ok().filter(|t| *t >= 0.0 && t.is_finite()),
                    _ => None,
                };
                let Some(timeout) = timeout else {
                    command_error(&line, &format!("expected `{verb} SERVICE [TIMEOUT_S]`"));
                    continue;
                };
                let timeout = Duration::from_secs_f64(timeout);
                let (node, service) = (Arc::clone(&node), (*service).to_owned());
                let task = if *verb == "call" {
                    match client(&node, &mut clients.hiroz, &service) {
                        Ok(client) => tokio::spawn(async move {
                            let request = TriggerRequest::default();
                            emit(&call(&node, &client, &request, &service, timeout).await);
                        }),
                        Err(e) => {
                            emit(&call_error(&service, "invalid", &e.to_string()));
                            continue;
                        }
                    }
                } else {
                    match client(&node, &mut clients.rosidl, &service) {
                        Ok(client) => tokio::spawn(async move {
                            let request = RosidlTriggerRequest::default();
                            emit(&call(&node, &client, &request, &service, timeout).await);
                        }),
                        Err(e) => {
                            emit(&call_error(&service, "invalid", &e.to_string()));
                            continue;
                        }
                    }
                };
                calls.push(task);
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
                match publisher.async_publish(&message).await {
                    Ok(()) => {
                        published += 1;
                        emit(&json!({"event": "published", "topic": topic, "count": published}));
                    }
                    Err(e) => command_error(&line, &e.to_string()),
                }
            }
            _ => command_error(
                &line,
                "expected `call`, `call-rosidl`, `pose`, `ping` or `quit`",
            ),
        }
    }
    for call in calls {
        let _ = call.await;
    }
    Ok(())
}

fn pose_message(numbers: &[&str]) -> Option<PoseStamped> {
    let [x, y, z, qx, qy, qz, qw, sec, nanosec] = numbers else {
        return None;
    };
    let f = |s: &str| s.parse::<f64>().ok();
    Some(PoseStamped {
        header: Header {
            stamp: Time {
                sec: sec.parse().ok()?,
                nanosec: nanosec.parse().ok()?,
            },
            frame_id: "mocap".into(),
        },
        pose: Pose {
            position: Point {
                x: f(x)?,
                y: f(y)?,
                z: f(z)?,
            },
            orientation: Quaternion {
                x: f(qx)?,
                y: f(qy)?,
                z: f(qz)?,
                w: f(qw)?,
            },
        },
    })
}

/// The client of `service` in `clients`, declared on first use.
fn client<S: ZService + ServiceTypeInfo>(
    node: &ZNode,
    clients: &mut HashMap<String, Arc<ZClient<S>>>,
    service: &str,
) -> Result<Arc<ZClient<S>>, Error> {
    if let Some(client) = clients.get(service) {
        return Ok(Arc::clone(client));
    }
    let client = Arc::new(node.create_client::<S>(service).build()?);
    clients.insert(service.to_owned(), Arc::clone(&client));
    Ok(client)
}

/// One Trigger call: waits up to `timeout` for a server in hiroz's graph (rclcpp's
/// `wait_for_service`), then for the response with the time left. Every answer carries
/// `request_cdr`, the request's bytes as hiroz serialized them (hex).
async fn call<S>(
    node: &ZNode,
    client: &ZClient<S>,
    request: &S::Request,
    service: &str,
    timeout: Duration,
) -> Value
where
    S: ZService<Response = TriggerResponse>,
{
    let start = Instant::now();
    let deadline = start + timeout;
    let request_cdr = hex_cdr(request);
    let graph = node.graph();
    while graph.count(EndpointKind::Service, service) == 0 {
        let now = Instant::now();
        if now >= deadline {
            let mut error = call_error(service, "not_available", "no server in the graph");
            error["request_cdr"] = json!(request_cdr);
            return error;
        }
        // the graph notifies its changes; the 100 ms bound makes a missed one harmless
        let wake = deadline.min(now + Duration::from_millis(100));
        let _ = tokio::time::timeout_at(wake, graph.change_notify.notified()).await;
    }
    let left = deadline.saturating_duration_since(Instant::now());
    let mut answer = match client.call_with_timeout(request, left).await {
        Ok(r) => json!({
            "event": "response",
            "service": service,
            "success": r.success,
            "message": r.message,
            "elapsed_s": start.elapsed().as_secs_f64(),
        }),
        Err(e) if hiroz::error::is_timeout(e.as_ref()) => {
            call_error(service, "timeout", &e.to_string())
        }
        // hiroz ends the call with this when its querier (fixed 10 s timeout) closes without
        // a reply, which is also what an error reply of the server becomes (hiroz drops it).
        Err(e) => call_error(service, "no_response", &e.to_string()),
    };
    answer["request_cdr"] = json!(request_cdr);
    answer
}
