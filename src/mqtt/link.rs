//! The appliance's connection to its broker: the one place that drives a rumqttc client for
//! publishing. A background thread runs the client's event loop (so keep-alives go out even
//! while the frame loop waits for a camera) and hands what happens to the caller as
//! [`LinkEvent`]s; the caller publishes without blocking.
//!
//! - `mqtt://host[:port]` (1883) or `mqtts://host[:port]` (8883, TLS with a CA file, client
//!   certificate optional), username and password optional;
//! - the last will (QoS 1) is the caller's: `offline` on `…/available` (retained) for the
//!   plain topics, so the broker says so when the box dies; a Sparkplug NDEATH, whose payload
//!   changes with every CONNECT ([`Will::payload`] is asked for each one, numbered from 0,
//!   and [`MqttLink::connection_number`] tells which one the current connection is);
//! - a session-scoped link (`drop_unsent_on_disconnect`, Sparkplug's) forgets what was not
//!   sent when a connection ends: a message of the old session (its `seq`) must not follow
//!   the new session's births;
//! - reconnects with exponential backoff (0.5 s doubling to 10 s, reset once connected), each
//!   attempt and loss reported as [`LinkEvent::Disconnected`] with its reason;
//! - [`LinkEvent::Sent`] reports the packet id of each publish in the order they were
//!   submitted and [`LinkEvent::Acked`] the broker's acknowledgement, so the caller can remove
//!   an event from its outbox only once the broker has it.
//!
//! Must not touch: topics and payloads (`crate::publish`), the outbox's files (`crate::store`).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crate::time::Backoff;
use rumqttc::{Client, Event, MqttOptions, Outgoing, Packet, QoS, TlsConfiguration, Transport};

/// The last will of a link's connections, published by the broker at QoS 1 when a
/// connection dies without a clean disconnect.
#[derive(Clone)]
pub struct Will {
    pub topic: String,
    /// The payload of the will for the link's n-th CONNECT (n from 0).
    pub payload: Arc<dyn Fn(u64) -> Vec<u8> + Send + Sync>,
    pub retain: bool,
}

impl Will {
    /// The same payload for every connection.
    pub fn fixed(topic: String, payload: &[u8], retain: bool) -> Will {
        let bytes = payload.to_vec();
        Will {
            topic,
            payload: Arc::new(move |_| bytes.clone()),
            retain,
        }
    }

    fn for_connect(&self, n: u64) -> rumqttc::LastWill {
        rumqttc::LastWill::new(
            self.topic.clone(),
            (self.payload)(n),
            QoS::AtLeastOnce,
            self.retain,
        )
    }
}

impl std::fmt::Debug for Will {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Will")
            .field("topic", &self.topic)
            .field("retain", &self.retain)
            .finish()
    }
}

/// Where the broker is: `mqtt://HOST[:PORT]` or `mqtts://HOST[:PORT]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrokerUrl {
    pub tls: bool,
    pub host: String,
    pub port: u16,
}

impl BrokerUrl {
    /// Parses a broker URL; the error says what a URL looks like.
    pub fn parse(url: &str) -> Result<BrokerUrl, String> {
        let (tls, rest) = if let Some(r) = url.strip_prefix("mqtts://") {
            (true, r)
        } else if let Some(r) = url.strip_prefix("mqtt://") {
            (false, r)
        } else {
            return Err(format!(
                "'{url}' is not a broker URL: expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT]"
            ));
        };
        let rest = rest.trim_end_matches('/');
        if rest.contains('/') || rest.contains('@') {
            return Err(format!(
                "'{url}': only HOST[:PORT] may follow the scheme (credentials go in [mqtt] username and password)"
            ));
        }
        let default_port = if tls { 8883 } else { 1883 };
        // A bare IPv6 address has colons of its own: it needs brackets to carry a port.
        let bare_ipv6 = rest.matches(':').count() > 1 && !rest.starts_with('[');
        let (host, port) = match rest.rsplit_once(':') {
            _ if bare_ipv6 => (rest.to_string(), default_port),
            Some((h, _)) if h.starts_with('[') && !h.ends_with(']') => {
                (rest.trim_matches(['[', ']']).to_string(), default_port)
            }
            Some((h, p)) => {
                let port =
                    p.parse::<u16>().ok().filter(|p| *p > 0).ok_or_else(|| {
                        format!("'{url}': port '{p}' is not a number in 1..=65535")
                    })?;
                (
                    h.trim_start_matches('[').trim_end_matches(']').to_string(),
                    port,
                )
            }
            None => (rest.to_string(), default_port),
        };
        if host.is_empty() {
            return Err(format!("'{url}': the host is missing"));
        }
        Ok(BrokerUrl { tls, host, port })
    }
}

impl std::fmt::Display for BrokerUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scheme = if self.tls { "mqtts" } else { "mqtt" };
        write!(f, "{scheme}://{}:{}", self.host, self.port)
    }
}

/// TLS material, PEM bytes.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TlsFiles {
    pub ca_pem: Vec<u8>,
    /// Client certificate and key, both or neither.
    pub client: Option<(Vec<u8>, Vec<u8>)>,
}

#[derive(Debug, Clone)]
pub struct LinkOptions {
    pub url: BrokerUrl,
    pub client_id: String,
    pub credentials: Option<(String, String)>,
    /// Required for `mqtts://`.
    pub tls: Option<TlsFiles>,
    pub keep_alive: Duration,
    /// What the broker publishes when a connection dies.
    pub last_will: Option<Will>,
    /// Requests queued towards the event loop before `publish` reports the queue full.
    pub queue: usize,
    /// Forget unsent publishes when a connection ends (see the module docs).
    pub drop_unsent_on_disconnect: bool,
}

/// What the link reports: the appliance core's vocabulary, so it hands events on as they are.
pub use crate::appliance::LinkEvent;

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("MQTT {url}: {message}")]
    Setup { url: String, message: String },
    #[error("MQTT {url}: the send queue is full (the broker is not keeping up or is gone)")]
    QueueFull { url: String },
    #[error("MQTT {url}: the client has stopped")]
    Stopped { url: String },
}

/// The first reconnect attempt follows a lost connection after this long; each failed
/// attempt doubles the wait up to [`RECONNECT_LONGEST`].
const RECONNECT_FIRST: Duration = Duration::from_millis(500);
/// The longest wait between attempts: a broker back from a restart or an outage is found
/// within this (the alarms kept in the outbox, a Sparkplug host's births), and a long outage
/// costs one TCP connect per interval.
const RECONNECT_LONGEST: Duration = Duration::from_secs(10);

/// Largest MQTT packet sent, bytes (mosquitto's default limit is 256 MiB).
pub const MAX_PACKET_BYTES: usize = 256 * 1024;
/// Largest MQTT packet received, bytes. A larger one makes the client drop the connection
/// before anything can look at it, so anyone allowed to write `request/#` could keep the box
/// off the broker with one retained oversized message: the limit is far above any request
/// (`publish::requests::MAX_REQUEST_BYTES`, refused with an error response above that) and
/// still bounds the memory one message takes. A broker's `message_size_limit` below it keeps
/// such messages away altogether.
pub const MAX_INCOMING_PACKET_BYTES: usize = 64 * 1024 * 1024;

/// Link events queued for the caller at most; more wait in the socket.
const EVENTS_QUEUED: usize = 4096;

/// A running link (see the module docs).
pub struct MqttLink {
    client: Client,
    events: Receiver<LinkEvent>,
    stop: Arc<AtomicBool>,
    connection_number: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
    url: String,
}

impl std::fmt::Debug for MqttLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MqttLink").field("url", &self.url).finish()
    }
}

/// Reads a PEM file for the TLS setup, naming it in the error.
pub fn read_pem(path: &PathBuf, what: &str) -> Result<Vec<u8>, String> {
    let bytes = crate::store::read_file::read_bytes(path)
        .map_err(|e| format!("{what} {}: {e}", path.display()))?;
    if !bytes.windows(10).any(|w| w == b"-----BEGIN") {
        return Err(format!(
            "{what} {}: not a PEM file (no -----BEGIN line)",
            path.display()
        ));
    }
    Ok(bytes)
}

impl MqttLink {
    /// Starts the link; it connects in the background (watch for [`LinkEvent::Connected`]).
    pub fn start(opts: LinkOptions) -> Result<MqttLink, LinkError> {
        let url = opts.url.to_string();
        let setup = |message: String| LinkError::Setup {
            url: url.clone(),
            message,
        };
        let mut mqtt =
            MqttOptions::new(opts.client_id.clone(), opts.url.host.clone(), opts.url.port);
        mqtt.set_keep_alive(opts.keep_alive.max(Duration::from_secs(5)));
        mqtt.set_clean_session(true);
        // rumqttc's default is 10 kB, and a calibration with its advice is more: a larger
        // publish would drop the connection (and be sent again, forever).
        mqtt.set_max_packet_size(MAX_INCOMING_PACKET_BYTES, MAX_PACKET_BYTES);
        if let Some((user, pass)) = &opts.credentials {
            mqtt.set_credentials(user.clone(), pass.clone());
        }
        if let Some(will) = &opts.last_will {
            mqtt.set_last_will(will.for_connect(0));
        }
        match (opts.url.tls, &opts.tls) {
            (true, Some(files)) => {
                mqtt.set_transport(Transport::tls_with_config(TlsConfiguration::Simple {
                    ca: files.ca_pem.clone(),
                    alpn: None,
                    client_auth: files.client.clone(),
                }));
            }
            (true, None) => {
                return Err(setup(
                    "mqtts:// needs [mqtt] ca_file (the CA that signed the broker's certificate)"
                        .into(),
                ))
            }
            (false, Some(_)) => {
                return Err(setup(
                    "TLS files are given but the URL is mqtt://: use mqtts://".into(),
                ))
            }
            (false, None) => {}
        }
        let (client, mut connection) = Client::new(mqtt, opts.queue.max(8));
        // Bounded: a flood of messages waits in the socket and the broker, not in this
        // process's memory (the thread blocks until the caller has taken some).
        let (tx, rx) = mpsc::sync_channel(EVENTS_QUEUED);
        let stop = Arc::new(AtomicBool::new(false));
        let stop_thread = stop.clone();
        let connection_number = Arc::new(AtomicU64::new(0));
        let number_thread = connection_number.clone();
        let will = opts.last_will.clone();
        let drop_unsent = opts.drop_unsent_on_disconnect;
        let thread = std::thread::Builder::new()
            .name("mqtt-link".into())
            .spawn(move || {
                let mut backoff = Backoff::new(RECONNECT_FIRST, RECONNECT_LONGEST);
                while let Ok(event) = connection.recv() {
                    if stop_thread.load(Ordering::Relaxed) {
                        // Keep driving until the disconnect has gone out, then leave.
                        if matches!(event, Ok(Event::Outgoing(Outgoing::Disconnect)) | Err(_)) {
                            break;
                        }
                    }
                    let out = match event {
                        Ok(Event::Incoming(Packet::ConnAck(_))) => {
                            backoff.succeeded();
                            Some(LinkEvent::Connected)
                        }
                        Ok(Event::Incoming(Packet::PubAck(ack))) => Some(LinkEvent::Acked {
                            packet_id: ack.pkid,
                        }),
                        Ok(Event::Incoming(Packet::Publish(p))) => Some(LinkEvent::Message {
                            topic: p.topic.clone(),
                            payload: p.payload.to_vec(),
                            retained: p.retain,
                        }),
                        Ok(Event::Outgoing(Outgoing::Publish(pkid))) => {
                            Some(LinkEvent::Sent { packet_id: pkid })
                        }
                        Ok(_) => None,
                        Err(e) => {
                            if stop_thread.load(Ordering::Relaxed) {
                                break;
                            }
                            let reason = describe_connection_error(&e);
                            // The next attempt is another CONNECT: its will may differ.
                            let next = number_thread.fetch_add(1, Ordering::SeqCst) + 1;
                            if let Some(w) = &will {
                                connection
                                    .eventloop
                                    .mqtt_options
                                    .set_last_will(w.for_connect(next));
                            }
                            if drop_unsent {
                                connection.eventloop.pending.clear();
                            }
                            if tx.send(LinkEvent::Disconnected { reason }).is_err() {
                                break;
                            }
                            // Sleep in small steps so a stop is not held up by the backoff.
                            let wait = backoff.failed();
                            let mut slept = Duration::ZERO;
                            while slept < wait && !stop_thread.load(Ordering::Relaxed) {
                                std::thread::sleep(Duration::from_millis(50));
                                slept += Duration::from_millis(50);
                            }
                            None
                        }
                    };
                    if let Some(ev) = out {
                        if tx.send(ev).is_err() {
                            break;
                        }
                    }
                }
            })
            .map_err(|e| setup(format!("cannot start the MQTT thread: {e}")))?;
        Ok(MqttLink {
            client,
            events: rx,
            stop,
            connection_number,
            thread: Some(thread),
            url,
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// The number of the link's current (or next) CONNECT, from 0: the `n` its will was made
    /// for. Read it on [`LinkEvent::Connected`].
    pub fn connection_number(&self) -> u64 {
        self.connection_number.load(Ordering::SeqCst)
    }

    /// Queues a publish without blocking.
    pub fn publish(
        &self,
        topic: &str,
        payload: &[u8],
        at_least_once: bool,
        retain: bool,
    ) -> Result<(), LinkError> {
        let qos = if at_least_once {
            QoS::AtLeastOnce
        } else {
            QoS::AtMostOnce
        };
        self.client
            .try_publish(topic, qos, retain, payload.to_vec())
            .map_err(|e| match e {
                rumqttc::ClientError::TryRequest(_) => LinkError::QueueFull {
                    url: self.url.clone(),
                },
                _ => LinkError::Stopped {
                    url: self.url.clone(),
                },
            })
    }

    /// Queues a subscription (QoS 1) without blocking.
    pub fn subscribe(&self, filter: &str) -> Result<(), LinkError> {
        self.client
            .try_subscribe(filter, QoS::AtLeastOnce)
            .map_err(|_| LinkError::QueueFull {
                url: self.url.clone(),
            })
    }

    /// The next event, waiting at most `timeout`.
    pub fn poll(&self, timeout: Duration) -> Option<LinkEvent> {
        match self.events.recv_timeout(timeout) {
            Ok(ev) => Some(ev),
            Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => None,
        }
    }

    /// Disconnects cleanly (the caller publishes `offline` first) and waits for the thread,
    /// at most `timeout`.
    pub fn stop(mut self, timeout: Duration) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.client.try_disconnect();
        let deadline = std::time::Instant::now() + timeout;
        if let Some(t) = self.thread.take() {
            while !t.is_finished() && std::time::Instant::now() < deadline {
                // Drain so the thread is never blocked on a full channel.
                let _ = self.events.recv_timeout(Duration::from_millis(20));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

/// A connection error in words a user can act on.
fn describe_connection_error(e: &rumqttc::ConnectionError) -> String {
    let text = e.to_string();
    let lower = text.to_lowercase();
    if lower.contains("certificate") || lower.contains("unknownissuer") || lower.contains("tls") {
        format!("TLS failed: {text} (check [mqtt] ca_file against the broker's certificate)")
    } else if lower.contains("refused")
        && lower.contains("connection")
        && !lower.contains("not authorized")
    {
        format!("cannot connect: {text}")
    } else {
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_urls_parse_with_default_ports_and_clear_errors() {
        assert_eq!(
            BrokerUrl::parse("mqtt://127.0.0.1").unwrap(),
            BrokerUrl {
                tls: false,
                host: "127.0.0.1".into(),
                port: 1883
            }
        );
        assert_eq!(
            BrokerUrl::parse("mqtts://broker.local:8884/").unwrap().port,
            8884
        );
        assert_eq!(BrokerUrl::parse("mqtts://b").unwrap().port, 8883);
        assert!(BrokerUrl::parse("tcp://b")
            .unwrap_err()
            .contains("mqtt://HOST"));
        assert!(BrokerUrl::parse("mqtt://b:0")
            .unwrap_err()
            .contains("1..=65535"));
        assert!(BrokerUrl::parse("mqtt://user:pw@b")
            .unwrap_err()
            .contains("username"));
        assert!(BrokerUrl::parse("mqtt://").unwrap_err().contains("host"));
    }
}
