//! The appliance's MQTT link against a real mosquitto: publishes reach an independent
//! subscriber and are acknowledged; a broker
//! outage is a reported disconnect followed by a reconnect; TLS with the right CA connects and
//! with the wrong one fails with a reason that names TLS.

use std::time::{Duration, Instant};

use cellwatch::mqtt::link::{BrokerUrl, LinkEvent, LinkOptions, MqttLink, TlsFiles};

use crate::broker::{Broker, Subscriber, TestCa};
use crate::support::scratch_dir;

fn options(url: &str, id: &str) -> LinkOptions {
    LinkOptions {
        url: BrokerUrl::parse(url).unwrap(),
        client_id: id.into(),
        credentials: None,
        tls: None,
        keep_alive: Duration::from_secs(5),
        last_will: Some(cellwatch::mqtt::link::Will::fixed(
            "cellwatch/test/available".into(),
            b"offline",
            true,
        )),
        drop_unsent_on_disconnect: false,
        queue: 64,
    }
}

/// Waits for an event matching `pred`, returning it and everything seen before.
fn wait(
    link: &MqttLink,
    timeout: Duration,
    pred: impl Fn(&LinkEvent) -> bool,
) -> (Option<LinkEvent>, Vec<LinkEvent>) {
    let deadline = Instant::now() + timeout;
    let mut seen = Vec::new();
    while Instant::now() < deadline {
        if let Some(ev) = link.poll(Duration::from_millis(50)) {
            if pred(&ev) {
                return (Some(ev), seen);
            }
            seen.push(ev);
        }
    }
    (None, seen)
}

#[test]
fn publishes_are_sent_acknowledged_and_received() {
    let broker = Broker::start("mqtt_link_basic");
    let sub = Subscriber::start(broker.port, "cellwatch/test/#");
    let link = MqttLink::start(options(&broker.url(), "cw-link-basic")).unwrap();
    let (ev, seen) = wait(&link, Duration::from_secs(10), |e| {
        *e == LinkEvent::Connected
    });
    assert!(ev.is_some(), "never connected: {seen:?}");
    link.publish("cellwatch/test/available", b"online", true, true)
        .unwrap();
    link.publish("cellwatch/test/events", br#"{"id":"1"}"#, true, false)
        .unwrap();
    let mut sent = Vec::new();
    let mut acked = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while acked.len() < 2 && Instant::now() < deadline {
        match link.poll(Duration::from_millis(50)) {
            Some(LinkEvent::Sent { packet_id }) => sent.push(packet_id),
            Some(LinkEvent::Acked { packet_id }) => acked.push(packet_id),
            _ => {}
        }
    }
    assert_eq!(sent.len(), 2, "{sent:?}");
    assert_eq!(acked, sent, "acknowledged in the order sent");
    let r = sub
        .wait_for(
            |r| r.topic == "cellwatch/test/events",
            Duration::from_secs(5),
        )
        .expect("the subscriber got the event");
    assert_eq!(r.payload, r#"{"id":"1"}"#);
    assert!(!r.retained);
    link.stop(Duration::from_secs(2));
}

/// A calibration with its advice is 12 kB of JSON: rumqttc's default 10 kB limit dropped the
/// connection at its first publish (found by recalibrate::a_long_press...).
#[test]
fn a_payload_of_100_kb_is_sent_without_losing_the_connection() {
    let broker = Broker::start("mqtt_link_large");
    let sub = Subscriber::start(broker.port, "cellwatch/test/#");
    let link = MqttLink::start(options(&broker.url(), "cw-link-large")).unwrap();
    let (ev, seen) = wait(&link, Duration::from_secs(10), |e| {
        *e == LinkEvent::Connected
    });
    assert!(ev.is_some(), "never connected: {seen:?}");
    let payload = format!("{{\"pad\":\"{}\"}}", "x".repeat(100_000));
    link.publish("cellwatch/test/calibration", payload.as_bytes(), true, true)
        .unwrap();
    let (acked, seen) = wait(&link, Duration::from_secs(10), |e| {
        matches!(e, LinkEvent::Acked { .. })
    });
    assert!(acked.is_some(), "not acknowledged: {seen:?}");
    assert!(
        !seen
            .iter()
            .any(|e| matches!(e, LinkEvent::Disconnected { .. })),
        "{seen:?}"
    );
    let r = sub
        .wait_for(
            |r| r.topic == "cellwatch/test/calibration",
            Duration::from_secs(5),
        )
        .expect("the subscriber got it");
    assert_eq!(r.payload.len(), payload.len());
    link.stop(Duration::from_secs(2));
}

#[test]
fn a_broker_outage_is_reported_and_the_link_reconnects_by_itself() {
    let mut broker = Broker::start("mqtt_link_outage");
    let sub = Subscriber::start(broker.port, "cellwatch/test/available");
    // (The last will is the appliance's SIGKILL test: the broker publishes it when the
    // process dies, which an outage of the broker itself cannot show.)
    let link = MqttLink::start(options(&broker.url(), "cw-link-outage")).unwrap();
    assert!(wait(&link, Duration::from_secs(10), |e| *e
        == LinkEvent::Connected)
    .0
    .is_some());
    link.publish("cellwatch/test/available", b"online", true, true)
        .unwrap();
    assert!(sub
        .wait_for(|r| r.payload == "online", Duration::from_secs(5))
        .is_some());

    broker.stop();
    let (ev, _) = wait(&link, Duration::from_secs(10), |e| {
        matches!(e, LinkEvent::Disconnected { .. })
    });
    assert!(ev.is_some(), "the outage was not reported");
    broker.restart();
    let (ev, seen) = wait(&link, Duration::from_secs(40), |e| {
        *e == LinkEvent::Connected
    });
    assert!(
        ev.is_some(),
        "no reconnect after the broker came back: {seen:?}"
    );
    link.stop(Duration::from_secs(2));
}

#[test]
fn tls_connects_with_the_right_ca_and_names_tls_with_the_wrong_one() {
    let dir = scratch_dir("mqtt_link_tls_ca");
    let ca = TestCa::make(&dir, "good");
    let other = TestCa::make(&dir, "other");
    let broker = Broker::start_tls("mqtt_link_tls", &ca);
    let url = format!("mqtts://127.0.0.1:{}", broker.port);

    let mut good = options(&url, "cw-link-tls-good");
    good.tls = Some(TlsFiles {
        ca_pem: std::fs::read(&ca.ca_pem).unwrap(),
        client: None,
    });
    let link = MqttLink::start(good).unwrap();
    let (ev, seen) = wait(&link, Duration::from_secs(10), |e| {
        *e == LinkEvent::Connected
    });
    assert!(
        ev.is_some(),
        "TLS with the right CA did not connect: {seen:?} {}",
        broker.log()
    );
    link.stop(Duration::from_secs(2));

    let mut bad = options(&url, "cw-link-tls-bad");
    bad.tls = Some(TlsFiles {
        ca_pem: std::fs::read(&other.ca_pem).unwrap(),
        client: None,
    });
    let link = MqttLink::start(bad).unwrap();
    let (ev, _) = wait(&link, Duration::from_secs(10), |e| {
        matches!(e, LinkEvent::Disconnected { .. })
    });
    match ev {
        Some(LinkEvent::Disconnected { reason }) => {
            assert!(reason.contains("TLS"), "{reason}");
        }
        other => panic!("expected a TLS failure, got {other:?}"),
    }
    link.stop(Duration::from_secs(2));

    // mqtts:// without a CA is a setup error that says what is needed.
    let e = MqttLink::start(options(&url, "cw-link-tls-none"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("ca_file"), "{e}");
}
