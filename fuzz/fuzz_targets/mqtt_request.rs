//! MQTT requests (`…/request/<cmd>` payloads) as the appliance core parses them: the first
//! byte picks the command (an unknown one included), the rest is the payload, parsed without a
//! key and with one (the signed envelope, its inner request, the device binding, the replay
//! list restored from arbitrary entries).
#![no_main]

use cellwatch::publish::requests::{parse_request, CommandAuth, SeenRequest};
use libfuzzer_sys::fuzz_target;

const COMMANDS: &[&str] = &[
    "rebaseline",
    "recalibrate",
    "cancel",
    "resync",
    "status",
    "calibration",
    "reboot",
];

fuzz_target!(|data: &[u8]| {
    let Some((&pick, payload)) = data.split_first() else {
        return;
    };
    let command = COMMANDS[pick as usize % COMMANDS.len()];
    let now = 1_765_630_000.0;
    let _ = parse_request(command, payload, None, now);
    let mut auth = CommandAuth::from_key_file_bytes(b"a fuzzing key of enough length").unwrap();
    auth.bind("cellwatch", "cell-a");
    auth.restore_seen(&[SeenRequest {
        received_unix_s: f64::from(pick) * 1e9,
        hmac: String::from_utf8_lossy(payload).chars().take(64).collect(),
    }]);
    if parse_request(command, payload, Some(&mut auth), now).is_ok() {
        // Only a request signed with the key gets through, and only once.
        assert!(parse_request(command, payload, Some(&mut auth), now).is_err());
    }
});
