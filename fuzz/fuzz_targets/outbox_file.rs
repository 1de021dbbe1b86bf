//! The files of the state directory the appliance reads back at start: an outbox message (a
//! topic line, the payload) and the list of seen signed requests (`requests-seen.json`).
#![no_main]

use cellwatch::store::outbox::parse_message_bytes;
use cellwatch::store::seen_requests;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let own = |t: &str| t == "cellwatch/cell-a/events";
    if let Ok((topic, payload)) = parse_message_bytes(data, &own) {
        assert_eq!(topic, "cellwatch/cell-a/events");
        assert_eq!(topic.len() + 1 + payload.len(), data.len());
    }
    let _ = parse_message_bytes(data, &|_: &str| true);
    let _ = seen_requests::parse(data);
});
