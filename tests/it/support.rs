//! Shared test helpers: where the published datasets are, and running the built binary.

use std::path::PathBuf;
use std::process::{Child, Command, Output};

/// A file of the published datasets, `../shared/datasets/vsb-ur3/FILE` beside the project: the
/// one way a test reaches them. In CI (the environment variable `CI` set to anything but empty,
/// `0` or `false`; CI runs with `CI=true`) the datasets are present, so a missing file FAILS the
/// test. Elsewhere the test is skipped, and says so on stderr; the caller returns.
#[allow(dead_code)]
pub fn vsb_dataset(file: &str) -> Option<PathBuf> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/datasets/vsb-ur3")
        .join(file);
    dataset_or_skip(path, running_in_ci())
}

/// Whether the tests run in CI (`CI` set, and not empty, `0` or `false`).
#[allow(dead_code)]
pub fn running_in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !matches!(v.trim(), "" | "0" | "false"))
}

/// `Some(path)` when it exists; otherwise a panic in CI, and a printed skip elsewhere.
#[allow(dead_code)]
pub fn dataset_or_skip(path: PathBuf, in_ci: bool) -> Option<PathBuf> {
    if path.exists() {
        return Some(path);
    }
    assert!(
        !in_ci,
        "{} is missing: the published datasets must be present in CI (CI is set)",
        path.display()
    );
    eprintln!(
        "skipped: {} is not present (outside CI a missing dataset skips the test)",
        path.display()
    );
    None
}

/// A child process of a test, killed and reaped when it is dropped: a test that fails halfway
/// leaves no `cellwatch run` behind to load the machine.
#[allow(dead_code)]
pub struct Process(Option<Child>);

#[allow(dead_code)]
impl Process {
    pub fn new(child: Child) -> Process {
        Process(Some(child))
    }

    /// Waits for the process to end by itself and collects its output.
    pub fn wait_with_output(mut self) -> std::io::Result<Output> {
        self.0.take().expect("a process").wait_with_output()
    }
}

impl std::ops::Deref for Process {
    type Target = Child;
    fn deref(&self) -> &Child {
        self.0.as_ref().expect("a process")
    }
}

impl std::ops::DerefMut for Process {
    fn deref_mut(&mut self) -> &mut Child {
        self.0.as_mut().expect("a process")
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Some(child) = self.0.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Runs the `cellwatch` binary with the given arguments.
#[allow(dead_code)]
pub fn cellwatch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(args)
        .output()
        .expect("run cellwatch binary")
}

/// Runs the `cellwatch` binary, which must succeed (its stderr in the message otherwise), and
/// reads its standard output as one JSON value.
#[allow(dead_code)]
pub fn cellwatch_json(args: &[&str]) -> serde_json::Value {
    let out = cellwatch(args);
    assert!(
        out.status.success(),
        "cellwatch {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("cellwatch {args:?}: not JSON: {e}"))
}

/// A fresh empty directory under the target dir for one test.
#[allow(dead_code)]
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The wire format a scripted RTDE controller speaks in the tests: a 3-byte header (uint16
/// big-endian total size, uint8 type) and a payload.
#[allow(dead_code)]
pub mod rtde_wire {
    use std::io::{Read, Write};
    use std::net::TcpStream;

    /// Reads one package: (type, payload).
    pub fn read_package(stream: &mut TcpStream) -> Result<(u8, Vec<u8>), String> {
        let mut header = [0u8; 3];
        stream
            .read_exact(&mut header)
            .map_err(|e| format!("server: reading a header: {e}"))?;
        let size = u16::from_be_bytes([header[0], header[1]]) as usize;
        let mut payload = vec![0u8; size.saturating_sub(3)];
        stream
            .read_exact(&mut payload)
            .map_err(|e| format!("server: reading a payload: {e}"))?;
        Ok((header[2], payload))
    }

    /// Reads one package that must be of type `ty`; returns its payload.
    pub fn expect(stream: &mut TcpStream, ty: u8) -> Result<Vec<u8>, String> {
        let (got, payload) = read_package(stream)?;
        if got != ty {
            return Err(format!(
                "server: expected a '{}' package, got '{}'",
                ty as char, got as char
            ));
        }
        Ok(payload)
    }

    /// The bytes of one package.
    pub fn package(ty: u8, payload: &[u8]) -> Vec<u8> {
        let mut pkg = ((payload.len() + 3) as u16).to_be_bytes().to_vec();
        pkg.push(ty);
        pkg.extend_from_slice(payload);
        pkg
    }

    pub fn send(stream: &mut TcpStream, ty: u8, payload: &[u8]) -> std::io::Result<()> {
        stream.write_all(&package(ty, payload))
    }
}

/// A real mosquitto broker on a free loopback port for the MQTT tests, and a test publisher.
#[allow(dead_code)]
pub mod broker {
    use std::sync::mpsc;
    use std::thread::{self, JoinHandle};
    use std::time::Duration;

    // The broker itself (plain, TLS, restartable) is `crate::broker`'s, the one mosquitto
    // starter of the tests.
    pub use crate::broker::{free_port, Broker};

    /// A test publisher: its event loop runs on a thread; `publish` waits for the broker's
    /// PubAck (QoS 1), `publish_now` does not wait (QoS 0).
    pub struct Publisher {
        client: rumqttc::Client,
        acks: mpsc::Receiver<()>,
        thread: Option<JoinHandle<()>>,
    }

    impl Publisher {
        pub fn connect(port: u16, client_id: &str) -> Publisher {
            let mut opts = rumqttc::MqttOptions::new(client_id, "127.0.0.1", port);
            opts.set_keep_alive(Duration::from_secs(5));
            let (client, mut connection) = rumqttc::Client::new(opts, 64);
            let (tx, acks) = mpsc::channel();
            let thread = thread::spawn(move || {
                for event in connection.iter() {
                    match event {
                        Ok(rumqttc::Event::Incoming(rumqttc::Packet::PubAck(_))) => {
                            if tx.send(()).is_err() {
                                return;
                            }
                        }
                        Ok(rumqttc::Event::Outgoing(rumqttc::Outgoing::Disconnect)) | Err(_) => {
                            return
                        }
                        Ok(_) => {}
                    }
                }
            });
            Publisher {
                client,
                acks,
                thread: Some(thread),
            }
        }

        pub fn publish(&self, topic: &str, payload: &[u8], retain: bool) {
            self.client
                .publish(topic, rumqttc::QoS::AtLeastOnce, retain, payload.to_vec())
                .unwrap();
            self.acks
                .recv_timeout(Duration::from_secs(5))
                .expect("the broker acknowledges the publish");
        }

        pub fn publish_now(&self, topic: &str, payload: &[u8]) {
            let _ =
                self.client
                    .try_publish(topic, rumqttc::QoS::AtMostOnce, false, payload.to_vec());
        }
    }

    impl Drop for Publisher {
        fn drop(&mut self) {
            let _ = self.client.disconnect();
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }
}
