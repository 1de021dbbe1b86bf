//! The MQTT room: the only importer of `rumqttc` in the crate. Owns the connection to a broker
//! (connect, confirmed subscription, keep-alive progress, reconnect after a failure, a bounded
//! goodbye) and hands out plain [`Message`]s, so no rumqttc type leaves this module. Deadlines
//! are measured on an injected [`Clock`](crate::time::Clock).
//!
//! Must not touch: payload formats (joint samples are parsed by `crate::joints::mqtt`, the
//! appliance's topics live in `publish/`), files, the measurement.
//!
//! `link` is the appliance's publishing connection (background event loop, last will, TLS,
//! reconnect with backoff, acknowledgements reported).

pub mod link;

use std::collections::VecDeque;
use std::time::Duration;

use rumqttc::{
    Client, Connection, Event, MqttOptions, Packet, QoS, RecvTimeoutError, SubscribeReasonCode,
};

use crate::time::SharedClock;

/// Where and how to connect. Validated by [`Subscriber::connect`].
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectOptions {
    /// Broker host name or address.
    pub host: String,
    /// Broker port (1883 for plain MQTT).
    pub port: u16,
    /// MQTT client id; must be unique on the broker.
    pub client_id: String,
    /// How long `connect` waits for the broker to accept the session and the subscription.
    pub connect_timeout: Duration,
    /// MQTT keep-alive; at least 1 s (rumqttc refuses less).
    pub keep_alive: Duration,
}

impl ConnectOptions {
    /// `Err((field, message))` for the first bad field.
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        if self.host.is_empty() {
            return Err(("host", "is empty"));
        }
        if self.client_id.is_empty() {
            return Err(("client_id", "is empty"));
        }
        if self.connect_timeout.is_zero() {
            return Err(("connect_timeout", "must be more than zero"));
        }
        if self.keep_alive < Duration::from_secs(1) {
            return Err(("keep_alive", "must be at least 1 s"));
        }
        Ok(())
    }

    /// `host:port`, as messages name the broker.
    pub fn broker(&self) -> String {
        format!("{}:{}", self.host, self.port)
    }
}

/// One message received on the subscription.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub topic: String,
    pub payload: Vec<u8>,
    /// Set for a retained message the broker replays on subscribing (old state, not news).
    pub retain: bool,
}

/// A broker failure; the message says what happened.
#[derive(Debug, thiserror::Error)]
pub enum MqttError {
    #[error("invalid option {field}: {message}")]
    Options { field: String, message: String },
    #[error("MQTT {broker}: {message}")]
    Broker { broker: String, message: String },
}

/// A session subscribed to one topic (or filter) at QoS 1, with a clean session: a persistent
/// one would replay queued, stale messages. After a broker failure (returned as an error) the
/// next [`Subscriber::next_message`] reconnects and subscribes again. The session only makes
/// progress inside `next_message` (keep-alive pings included): call it at least once per
/// keep-alive interval.
pub struct Subscriber {
    client: Client,
    connection: Connection,
    broker: String,
    topic: String,
    clock: SharedClock,
    /// Messages that arrived while `connect` waited for the subscription, handed out first.
    pending: VecDeque<Message>,
}

impl std::fmt::Debug for Subscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber")
            .field("broker", &self.broker)
            .field("topic", &self.topic)
            .finish()
    }
}

impl Subscriber {
    /// Connects, subscribes and waits until the broker has confirmed the subscription, so
    /// nothing published after this returns is missed.
    pub fn connect(
        opts: &ConnectOptions,
        topic: &str,
        clock: SharedClock,
    ) -> Result<Self, MqttError> {
        if let Err((field, message)) = opts.validate() {
            return Err(MqttError::Options {
                field: format!("mqtt.{field}"),
                message: message.into(),
            });
        }
        if topic.is_empty() {
            return Err(MqttError::Options {
                field: "mqtt.topic".into(),
                message: "is empty".into(),
            });
        }
        let mut mqtt = MqttOptions::new(opts.client_id.clone(), opts.host.clone(), opts.port);
        mqtt.set_keep_alive(opts.keep_alive);
        mqtt.set_clean_session(true);
        let (client, connection) = Client::new(mqtt, 16);
        let mut s = Subscriber {
            client,
            connection,
            broker: opts.broker(),
            topic: topic.to_string(),
            clock,
            pending: VecDeque::new(),
        };
        s.wait_for_subscription(opts.connect_timeout)?;
        Ok(s)
    }

    /// The broker as `host:port`.
    pub fn broker(&self) -> &str {
        &self.broker
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    fn error(&self, message: String) -> MqttError {
        MqttError::Broker {
            broker: self.broker.clone(),
            message,
        }
    }

    fn wait_for_subscription(&mut self, timeout: Duration) -> Result<(), MqttError> {
        let deadline = self.clock.now() + timeout;
        loop {
            let now = self.clock.now();
            if now >= deadline {
                return Err(self.error(format!(
                    "no confirmed subscription to '{}' within {} s",
                    self.topic,
                    timeout.as_secs_f64()
                )));
            }
            match self.connection.recv_timeout(deadline - now) {
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(self.error("the MQTT client stopped".into()))
                }
                Ok(Err(e)) => return Err(self.error(format!("cannot connect: {e}"))),
                Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => self.subscribe(true)?,
                Ok(Ok(Event::Incoming(Packet::SubAck(ack)))) => {
                    if ack
                        .return_codes
                        .iter()
                        .any(|c| matches!(c, SubscribeReasonCode::Failure))
                    {
                        return Err(self.error(format!(
                            "the broker refused the subscription to '{}'",
                            self.topic
                        )));
                    }
                    return Ok(());
                }
                // Normally nothing arrives before the SubAck; keep whatever does.
                Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                    self.pending.push_back(message(&p));
                }
                Ok(Ok(_)) => {}
            }
        }
    }

    /// Queues the subscription. At connect the request channel is empty, so blocking is
    /// harmless; inside `next_message` it must not block, hence `try_`.
    fn subscribe(&mut self, blocking: bool) -> Result<(), MqttError> {
        let r = if blocking {
            self.client.subscribe(self.topic.clone(), QoS::AtLeastOnce)
        } else {
            self.client
                .try_subscribe(self.topic.clone(), QoS::AtLeastOnce)
        };
        r.map_err(|e| self.error(format!("cannot subscribe to '{}': {e}", self.topic)))
    }

    /// The next message within `timeout`, `Ok(None)` when none came.
    pub fn next_message(&mut self, timeout: Duration) -> Result<Option<Message>, MqttError> {
        if let Some(m) = self.pending.pop_front() {
            return Ok(Some(m));
        }
        let deadline = self.clock.now() + timeout;
        loop {
            let now = self.clock.now();
            if now >= deadline {
                return Ok(None);
            }
            match self.connection.recv_timeout(deadline - now) {
                Err(RecvTimeoutError::Timeout) => return Ok(None),
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(self.error("the MQTT client stopped".into()))
                }
                Ok(Err(e)) => {
                    return Err(
                        self.error(format!("connection lost ({e}); the next call reconnects"))
                    )
                }
                // A reconnect with a clean session has lost the subscription.
                Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => self.subscribe(false)?,
                Ok(Ok(Event::Incoming(Packet::Publish(p)))) => return Ok(Some(message(&p))),
                Ok(Ok(_)) => {}
            }
        }
    }
}

fn message(p: &rumqttc::Publish) -> Message {
    Message {
        topic: p.topic.clone(),
        payload: p.payload.to_vec(),
        retain: p.retain,
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        // Say goodbye so the broker does not wait for the keep-alive; bounded, best effort.
        if self.client.try_disconnect().is_ok() {
            let deadline = self.clock.now() + Duration::from_millis(200);
            while self.clock.now() < deadline {
                match self.connection.recv_timeout(Duration::from_millis(50)) {
                    Ok(Ok(Event::Outgoing(rumqttc::Outgoing::Disconnect)))
                    | Ok(Err(_))
                    | Err(_) => break,
                    Ok(Ok(_)) => {}
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_validated() {
        let good = ConnectOptions {
            host: "127.0.0.1".into(),
            port: 1883,
            client_id: "c".into(),
            connect_timeout: Duration::from_secs(1),
            keep_alive: Duration::from_secs(5),
        };
        assert_eq!(good.validate(), Ok(()));
        assert_eq!(good.broker(), "127.0.0.1:1883");
        let short = ConnectOptions {
            keep_alive: Duration::from_millis(500),
            ..good.clone()
        };
        assert_eq!(short.validate().unwrap_err().0, "keep_alive");
        let no_host = ConnectOptions {
            host: String::new(),
            ..good
        };
        assert_eq!(no_host.validate().unwrap_err().0, "host");
    }
}
