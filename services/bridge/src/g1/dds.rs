//! The DDS side of the `g1` backend (rustdds): one participant, the topics
//! of the G1, and the request/response RPC of Unitree's services.
//!
//! QoS follows Unitree's: writers reliable keep-last 1 (a reliable writer
//! matches both reliable and best-effort readers), readers best effort with
//! keep-last 64 (keep-last 1 loses most of a 500 Hz stream to the reader
//! thread's scheduling).

use std::net::IpAddr;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

use byteorder::LittleEndian;
use rustdds::no_key::{DataReader, DataWriter};
use rustdds::policy::{History, Reliability};
use rustdds::serialization::{CDRDeserializerAdapter, CDRSerializerAdapter};
use rustdds::{
    DomainParticipant, DomainParticipantBuilder, Publisher, QosPolicies, QosPolicyBuilder, Subscriber, Timestamp,
    TopicKind,
};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::msg::{self, HandCmd, HandState, LowCmd, LowState, Request, Response, type_names};

/// A writer of `D` in CDR little endian.
pub type Writer<D> = DataWriter<D, CDRSerializerAdapter<D, LittleEndian>>;
/// A reader of `D` in CDR.
pub type Reader<D> = DataReader<D, CDRDeserializerAdapter<D>>;

/// Topic names.
pub mod topics {
    /// Low-level commands to the robot.
    pub const LOW_CMD: &str = "rt/lowcmd";
    /// Low-level state from the robot.
    pub const LOW_STATE: &str = "rt/lowstate";
    /// The arm overlay while Unitree's walking runs.
    pub const ARM_SDK: &str = "rt/arm_sdk";
    /// Hand commands, left and right.
    pub const HAND_CMD: [&str; 2] = ["rt/dex3/left/cmd", "rt/dex3/right/cmd"];
    /// Hand states, left and right.
    pub const HAND_STATE: [&str; 2] = ["rt/dex3/left/state", "rt/dex3/right/state"];
}

/// A DDS failure.
#[derive(Debug, thiserror::Error)]
pub enum DdsError {
    /// Creating the participant or an entity failed.
    #[error("dds: cannot create {what}: {message}")]
    Create {
        /// What.
        what: String,
        /// rustdds' message.
        message: String,
    },
    /// Writing a sample failed.
    #[error("dds: write on {topic} failed: {message}")]
    Write {
        /// The topic.
        topic: String,
        /// rustdds' message.
        message: String,
    },
    /// An RPC got no response in time.
    #[error("{service} api {api_id}: no response within {timeout_ms} ms")]
    Timeout {
        /// The service.
        service: String,
        /// The API id.
        api_id: i64,
        /// The wait.
        timeout_ms: u64,
    },
    /// An RPC answered a non-zero code.
    #[error("{service} api {api_id}: answered code {code}")]
    Code {
        /// The service.
        service: String,
        /// The API id.
        api_id: i64,
        /// The code.
        code: i32,
    },
}

fn create_err(what: impl Into<String>) -> impl FnOnce(rustdds::dds::CreateError) -> DdsError {
    let what = what.into();
    move |e| DdsError::Create { what, message: e.to_string() }
}

/// QoS of the writers: reliable, keep-last 1.
fn writer_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(5) })
        .history(History::KeepLast { depth: 1 })
        .build()
}

/// QoS of the state readers: best effort, keep-last 64.
fn reader_qos() -> QosPolicies {
    QosPolicyBuilder::new().reliability(Reliability::BestEffort).history(History::KeepLast { depth: 64 }).build()
}

/// QoS of the RPC endpoints: reliable, keep-last 10.
fn rpc_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(50) })
        .history(History::KeepLast { depth: 10 })
        .build()
}

/// The participant and its publisher and subscriber.
pub struct Participant {
    dp: DomainParticipant,
    publisher: Publisher,
    subscriber: Subscriber,
}

impl std::fmt::Debug for Participant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Participant").field("domain", &self.dp.domain_id()).finish_non_exhaustive()
    }
}

impl Participant {
    /// Joins `domain`, on the interfaces with the addresses `only` (all
    /// interfaces when empty).
    pub fn new(domain: u16, only: &[IpAddr]) -> Result<Self, DdsError> {
        let mut b = DomainParticipantBuilder::new(domain);
        if !only.is_empty() {
            b = b.with_only_networks(only.iter().copied());
        }
        let dp = b.build().map_err(create_err(format!("a participant on domain {domain}")))?;
        let publisher = dp.create_publisher(&writer_qos()).map_err(create_err("the publisher"))?;
        let subscriber = dp.create_subscriber(&reader_qos()).map_err(create_err("the subscriber"))?;
        Ok(Participant { dp, publisher, subscriber })
    }

    fn topic(&self, name: &str, type_name: &str, qos: &QosPolicies) -> Result<rustdds::Topic, DdsError> {
        self.dp
            .create_topic(name.to_owned(), type_name.to_owned(), qos, TopicKind::NoKey)
            .map_err(create_err(format!("topic {name}")))
    }

    /// A writer on `name`.
    pub fn writer<D: Serialize>(&self, name: &str, type_name: &str) -> Result<Writer<D>, DdsError> {
        let topic = self.topic(name, type_name, &writer_qos())?;
        self.publisher
            .create_datawriter_no_key_cdr::<D>(&topic, Some(writer_qos()))
            .map_err(create_err(format!("a writer on {name}")))
    }

    /// A reader on `name`.
    pub fn reader<D: DeserializeOwned + 'static>(&self, name: &str, type_name: &str) -> Result<Reader<D>, DdsError> {
        let topic = self.topic(name, type_name, &reader_qos())?;
        self.subscriber
            .create_datareader_no_key_cdr::<D>(&topic, Some(reader_qos()))
            .map_err(create_err(format!("a reader on {name}")))
    }

    /// An RPC client of Unitree service `service`.
    pub fn rpc(&self, service: &str) -> Result<RpcClient, DdsError> {
        let req = format!("rt/api/{service}/request");
        let resp = format!("rt/api/{service}/response");
        let qos = rpc_qos();
        let req_topic = self.topic(&req, type_names::REQUEST, &qos)?;
        let resp_topic = self.topic(&resp, type_names::RESPONSE, &qos)?;
        let writer = self
            .publisher
            .create_datawriter_no_key_cdr::<Request>(&req_topic, Some(qos.clone()))
            .map_err(create_err(format!("a writer on {req}")))?;
        let reader = self
            .subscriber
            .create_datareader_no_key_cdr::<Response>(&resp_topic, Some(qos))
            .map_err(create_err(format!("a reader on {resp}")))?;
        Ok(RpcClient { service: service.to_owned(), writer, reader })
    }
}

/// The endpoints the 500 Hz loop owns.
pub struct BodyLink {
    /// `rt/lowcmd`.
    pub low_cmd: Writer<LowCmd>,
    /// `rt/arm_sdk`.
    pub arm_sdk: Writer<LowCmd>,
    /// `rt/dex3/{left,right}/cmd`.
    pub hand_cmd: [Writer<HandCmd>; 2],
    /// `rt/lowstate`.
    pub low_state: Reader<LowState>,
    /// `rt/dex3/{left,right}/state`.
    pub hand_state: [Reader<HandState>; 2],
}

impl std::fmt::Debug for BodyLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BodyLink").finish_non_exhaustive()
    }
}

impl BodyLink {
    /// Creates every body endpoint on `p`.
    pub fn new(p: &Participant) -> Result<Self, DdsError> {
        Ok(BodyLink {
            low_cmd: p.writer(topics::LOW_CMD, type_names::LOW_CMD)?,
            arm_sdk: p.writer(topics::ARM_SDK, type_names::LOW_CMD)?,
            hand_cmd: [
                p.writer(topics::HAND_CMD[0], type_names::HAND_CMD)?,
                p.writer(topics::HAND_CMD[1], type_names::HAND_CMD)?,
            ],
            low_state: p.reader(topics::LOW_STATE, type_names::LOW_STATE)?,
            hand_state: [
                p.reader(topics::HAND_STATE[0], type_names::HAND_STATE)?,
                p.reader(topics::HAND_STATE[1], type_names::HAND_STATE)?,
            ],
        })
    }

    /// The newest sample waiting on `reader`, if any (older ones dropped).
    pub fn latest<D: DeserializeOwned + 'static>(reader: &mut Reader<D>) -> Option<D> {
        let mut last = None;
        while let Ok(Some(s)) = reader.take_next_sample() {
            last = Some(s.into_value());
        }
        last
    }
}

/// Writes `sample` on `writer`, naming `topic` in the error. The sample
/// carries its DDS source timestamp (INFO_TS, wall clock), as CycloneDDS
/// writers on the robot's side stamp theirs; without it the reader sees 0
/// and cannot tell when a command was written from when it arrived.
pub fn write<D: Serialize>(writer: &Writer<D>, topic: &str, sample: D) -> Result<(), DdsError> {
    writer
        .write(sample, Some(Timestamp::now()))
        .map_err(|e| DdsError::Write { topic: topic.to_owned(), message: e.to_string() })
}

static NEXT_ID: AtomicI64 = AtomicI64::new(1);

fn next_request_id() -> i64 {
    // Unique within this process and unlikely to collide with another
    // client's: wall-clock microseconds plus a counter.
    let base = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_micros()).unwrap_or(0))
        .unwrap_or(0);
    base.wrapping_add(NEXT_ID.fetch_add(1, Ordering::Relaxed))
}

/// A client of one Unitree RPC service over `rt/api/<service>/{request,response}`.
pub struct RpcClient {
    service: String,
    writer: Writer<Request>,
    reader: Reader<Response>,
}

impl std::fmt::Debug for RpcClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RpcClient").field("service", &self.service).finish_non_exhaustive()
    }
}

impl RpcClient {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    fn request(&self, api_id: i64, parameter: &str, noreply: bool) -> Result<i64, DdsError> {
        let id = next_request_id();
        let req = Request {
            header: msg::RequestHeader {
                identity: msg::RequestIdentity { id, api_id },
                lease: msg::RequestLease { id: 0 },
                policy: msg::RequestPolicy { priority: 0, noreply },
            },
            parameter: parameter.to_owned(),
            binary: vec![],
        };
        write(&self.writer, &format!("rt/api/{}/request", self.service), req)?;
        Ok(id)
    }

    /// Sends a request without waiting for the answer (stale answers are
    /// dropped by the next [`RpcClient::call`]).
    pub fn send(&mut self, api_id: i64, parameter: &str) -> Result<(), DdsError> {
        self.request(api_id, parameter, false).map(|_| ())
    }

    /// Sends a request and waits up to `timeout` for its answer: `Ok(data)`
    /// for code 0.
    pub fn call(&mut self, api_id: i64, parameter: &str, timeout: Duration) -> Result<String, DdsError> {
        // Drop answers to earlier requests.
        while let Ok(Some(_)) = self.reader.take_next_sample() {}
        let id = self.request(api_id, parameter, false)?;
        let deadline = Instant::now() + timeout;
        loop {
            while let Ok(Some(s)) = self.reader.take_next_sample() {
                let r = s.into_value();
                if r.header.identity.id == id {
                    if r.header.status.code != 0 {
                        return Err(DdsError::Code {
                            service: self.service.clone(),
                            api_id,
                            code: r.header.status.code,
                        });
                    }
                    return Ok(r.data);
                }
            }
            if Instant::now() >= deadline {
                return Err(DdsError::Timeout {
                    service: self.service.clone(),
                    api_id,
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}
