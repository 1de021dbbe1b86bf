//! Real MQTT parts for the tests: a mosquitto broker on a free loopback port (plain or TLS with
//! a test CA made by openssl, stoppable and restartable on the same port), and mosquitto_sub as
//! the independent client that records what a subscriber receives.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::support::scratch_dir;

pub const MOSQUITTO: &str = "/usr/sbin/mosquitto";
pub const MOSQUITTO_SUB: &str = "/usr/bin/mosquitto_sub";

/// A free loopback TCP port for a server the test starts later (a broker, a web view).
///
/// Taken below the kernel's ephemeral range (32768-60999 on Debian), so no `bind(0)` and no
/// outgoing connection elsewhere on the machine can be handed the same port between this call
/// and the server's bind; and each port once per test process, so two tests running in
/// parallel never get the same one. A port something else already holds is skipped.
pub fn free_port() -> u16 {
    use std::sync::atomic::{AtomicU32, Ordering};
    const FIRST: u32 = 20000;
    const SPAN: u32 = 12000;
    static CALLS: AtomicU32 = AtomicU32::new(0);
    // Offset by pid, so two test processes side by side start far apart.
    let offset = (std::process::id() % 40) * 300;
    for _ in 0..SPAN {
        let n = CALLS.fetch_add(1, Ordering::SeqCst);
        let port = (FIRST + (offset + n) % SPAN) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no free loopback port in {FIRST}..{}", FIRST + SPAN);
}

/// A test CA, and a server certificate for 127.0.0.1/localhost signed by it.
pub struct TestCa {
    pub ca_pem: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
}

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run openssl (Debian package openssl)");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl TestCa {
    /// Makes a CA named `name` in `dir` and a server certificate signed by it.
    pub fn make(dir: &Path, name: &str) -> TestCa {
        std::fs::create_dir_all(dir).unwrap();
        let ca_key = format!("{name}-ca.key");
        let ca_pem = format!("{name}-ca.pem");
        openssl(
            dir,
            &[
                "req",
                "-x509",
                "-newkey",
                "rsa:2048",
                "-nodes",
                "-days",
                "2",
                "-subj",
                &format!("/CN={name} test CA"),
                "-keyout",
                &ca_key,
                "-out",
                &ca_pem,
            ],
        );
        let ext = dir.join(format!("{name}-san.ext"));
        std::fs::write(&ext, "subjectAltName=IP:127.0.0.1,DNS:localhost\n").unwrap();
        openssl(
            dir,
            &[
                "req",
                "-newkey",
                "rsa:2048",
                "-nodes",
                "-subj",
                "/CN=127.0.0.1",
                "-keyout",
                &format!("{name}-server.key"),
                "-out",
                &format!("{name}-server.csr"),
            ],
        );
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &format!("{name}-server.csr"),
                "-CA",
                &ca_pem,
                "-CAkey",
                &ca_key,
                "-CAcreateserial",
                "-days",
                "2",
                "-extfile",
                &format!("{name}-san.ext"),
                "-out",
                &format!("{name}-server.pem"),
            ],
        );
        // mosquitto drops root for its own user, which must read the (test-only) key.
        use std::os::unix::fs::PermissionsExt;
        let key = dir.join(format!("{name}-server.key"));
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
        TestCa {
            ca_pem: dir.join(ca_pem),
            server_cert: dir.join(format!("{name}-server.pem")),
            server_key: dir.join(format!("{name}-server.key")),
        }
    }
}

/// A mosquitto process; killed when dropped (also on a panic).
pub struct Broker {
    child: Option<Child>,
    pub port: u16,
    dir: PathBuf,
    conf: PathBuf,
}

impl Broker {
    /// A plain broker on a free port.
    pub fn start(name: &str) -> Broker {
        let dir = scratch_dir(name);
        let port = free_port();
        let conf = dir.join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!("listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"),
        )
        .unwrap();
        Broker::run(dir, conf, port)
    }

    /// A plain broker on a free port whose config ends with `extra(port, dir)` (persistence,
    /// a bridge, ...; `persistence false` unless `extra` sets it).
    #[allow(dead_code)]
    pub fn start_with(name: &str, extra: &dyn Fn(u16, &Path) -> String) -> Broker {
        let dir = scratch_dir(name);
        let port = free_port();
        let conf = dir.join("mosquitto.conf");
        let extra = extra(port, &dir);
        // A broker started as root drops to the user `mosquitto`, which cannot write its
        // persistence file into the test's directory: it stays root then.
        let persistence = if extra.contains("persistence ") {
            "user root\n"
        } else {
            "persistence false\n"
        };
        std::fs::write(
            &conf,
            format!("listener {port} 127.0.0.1\nallow_anonymous true\n{persistence}{extra}"),
        )
        .unwrap();
        Broker::run(dir, conf, port)
    }

    /// A TLS broker on a free port, with the server certificate of `ca`.
    pub fn start_tls(name: &str, ca: &TestCa) -> Broker {
        let dir = scratch_dir(name);
        let port = free_port();
        let conf = dir.join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!(
                "listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\ncafile {}\ncertfile {}\nkeyfile {}\n",
                ca.ca_pem.display(),
                ca.server_cert.display(),
                ca.server_key.display()
            ),
        )
        .unwrap();
        Broker::run(dir, conf, port)
    }

    fn run(dir: PathBuf, conf: PathBuf, port: u16) -> Broker {
        assert!(
            Path::new(MOSQUITTO).exists(),
            "the MQTT tests need the mosquitto broker at {MOSQUITTO}: install the Debian package \
             `mosquitto` (scripts/deps.sh lists it)"
        );
        let mut b = Broker {
            child: None,
            port,
            dir,
            conf,
        };
        b.restart();
        b
    }

    /// Starts the broker (again) on its port and waits until it listens.
    pub fn restart(&mut self) {
        assert!(self.child.is_none(), "the broker is running");
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.join("mosquitto.log"))
            .unwrap();
        // Ready when *this* mosquitto says it runs (its log is appended across restarts; the
        // count is taken before it starts, or a quick start would be counted as an old one) and
        // the port answers: a connect alone could reach another server on the port while this
        // broker is about to fail its bind.
        let runs_before = self.log().matches(" running").count();
        let child = Command::new(MOSQUITTO)
            .arg("-c")
            .arg(&self.conf)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {MOSQUITTO}: {e}"));
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(Some(status)) = self.child.as_mut().unwrap().try_wait() {
                panic!("mosquitto exited ({status}): {}", self.log());
            }
            if self.log().matches(" running").count() > runs_before
                && TcpStream::connect(("127.0.0.1", self.port)).is_ok()
            {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "mosquitto did not listen on port {} within 30 s: {}",
                self.port,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Stops the broker as `systemctl stop` would (SIGTERM: it saves its persistence file).
    #[allow(dead_code)]
    pub fn stop_gracefully(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Stops the broker (as an outage would).
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    pub fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("mosquitto.log")).unwrap_or_default()
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.stop();
    }
}

/// One message as mosquitto_sub printed it.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub topic: String,
    pub retained: bool,
    pub payload: String,
}

/// mosquitto_sub on a topic filter, recording every message (with its retained flag).
pub struct Subscriber {
    child: Child,
    received: Arc<Mutex<Vec<Received>>>,
}

impl Subscriber {
    /// Subscribes (QoS 1) and waits until the subscription is in place.
    pub fn start(port: u16, filter: &str) -> Subscriber {
        Subscriber::start_as(port, filter, None)
    }

    /// [`Subscriber::start`] with a persistent session under `client_id` (`None`: a clean
    /// session): a broker with persistence keeps what arrives while it is away.
    pub fn start_as(port: u16, filter: &str, client_id: Option<&str>) -> Subscriber {
        assert!(
            Path::new(MOSQUITTO_SUB).exists(),
            "the MQTT tests need mosquitto_sub at {MOSQUITTO_SUB}: install the Debian package \
             `mosquitto-clients` (scripts/deps.sh lists it)"
        );
        let received = Arc::new(Mutex::new(Vec::new()));
        let (child, stderr) = Subscriber::spawn(port, filter, client_id, &received);
        let mut sub = Subscriber { child, received };
        let mut stderr = vec![stderr];
        // Ready once a message on its own readiness topic comes through. A mosquitto_sub that
        // gave up (it does not retry a refused connect) is started again until the deadline.
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = sub.child.try_wait() {
                let (child, err) = Subscriber::spawn(port, filter, client_id, &sub.received);
                sub.child = child;
                stderr.push(err);
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = Command::new("/usr/bin/mosquitto_pub")
                .args([
                    "-h",
                    "127.0.0.1",
                    "-p",
                    &port.to_string(),
                    "-t",
                    "cellwatch-test/subscriber-ready",
                    "-m",
                    "ready",
                ])
                .stderr(Stdio::null())
                .status();
            if sub
                .wait_for(
                    |r| r.topic == "cellwatch-test/subscriber-ready",
                    Duration::from_millis(300),
                )
                .is_some()
            {
                return sub;
            }
        }
        let said: Vec<String> = stderr.iter().map(|e| e.lock().unwrap().clone()).collect();
        panic!(
            "mosquitto_sub did not subscribe on port {port} within 30 s ({} start(s)); it said: {:?}",
            said.len(),
            said
        );
    }

    /// Starts one mosquitto_sub whose messages go to `received`; its stderr is collected.
    fn spawn(
        port: u16,
        filter: &str,
        client_id: Option<&str>,
        received: &Arc<Mutex<Vec<Received>>>,
    ) -> (Child, Arc<Mutex<String>>) {
        let mut child = Command::new(MOSQUITTO_SUB)
            .args([
                "-h",
                "127.0.0.1",
                "-p",
                &port.to_string(),
                "-q",
                "1",
                "-t",
                filter,
                "-F",
                "%r\t%t\t%p",
            ])
            .args(["-t", "cellwatch-test/subscriber-ready"])
            .args(match client_id {
                Some(id) => vec!["-c", "-i", id],
                None => vec![],
            })
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start mosquitto_sub");
        let stdout = child.stdout.take().unwrap();
        let mut stderr = child.stderr.take().unwrap();
        let said = Arc::new(Mutex::new(String::new()));
        let said_sink = said.clone();
        let sink = received.clone();
        // Named for scripts/cpu-quota.sh --outside: the independent client is not the box.
        std::thread::Builder::new()
            .name("mosquitto-sub".into())
            .spawn(move || {
                // Binary payloads (Sparkplug's protobuf) are not UTF-8: read bytes, keep the
                // topic whole and the payload lossy.
                for line in BufReader::new(stdout).split(b'\n') {
                    let Ok(line) = line else { break };
                    let line = String::from_utf8_lossy(&line);
                    let mut parts = line.splitn(3, '\t');
                    let (Some(r), Some(t), Some(p)) = (parts.next(), parts.next(), parts.next())
                    else {
                        continue;
                    };
                    sink.lock().unwrap().push(Received {
                        topic: t.to_string(),
                        retained: r == "1",
                        payload: p.to_string(),
                    });
                }
            })
            .expect("the subscriber's reader thread");
        std::thread::Builder::new()
            .name("mosquitto-sub".into())
            .spawn(move || {
                let mut text = String::new();
                let _ = std::io::Read::read_to_string(&mut stderr, &mut text);
                *said_sink.lock().unwrap() = text;
            })
            .expect("the subscriber's stderr thread");
        (child, said)
    }

    /// Everything received so far, readiness pings left out.
    #[allow(dead_code)]
    pub fn messages(&self) -> Vec<Received> {
        self.received
            .lock()
            .unwrap()
            .iter()
            .filter(|r| r.topic != "cellwatch-test/subscriber-ready")
            .cloned()
            .collect()
    }

    /// Waits for a message matching `pred`.
    pub fn wait_for(
        &self,
        pred: impl Fn(&Received) -> bool,
        timeout: Duration,
    ) -> Option<Received> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(r) = self.received.lock().unwrap().iter().find(|r| pred(r)) {
                return Some(r.clone());
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The helpers' own guarantees, which every MQTT test leans on.
mod tests {
    use super::*;

    #[test]
    fn a_subscriber_started_while_its_broker_is_down_subscribes_once_it_is_back() {
        let mut broker = Broker::start("subscriber_before_broker");
        broker.stop();
        let port = broker.port;
        let waiting = std::thread::spawn(move || Subscriber::start(port, "helpers/#"));
        std::thread::sleep(Duration::from_millis(1500));
        broker.restart();
        let sub = waiting
            .join()
            .expect("the subscriber comes up with the broker");
        let sent = Command::new("/usr/bin/mosquitto_pub")
            .args(["-h", "127.0.0.1", "-p", &port.to_string()])
            .args(["-q", "1", "-t", "helpers/one", "-m", "1"])
            .status()
            .unwrap();
        assert!(sent.success());
        assert!(sub
            .wait_for(|r| r.topic == "helpers/one", Duration::from_secs(10))
            .is_some());
    }

    #[test]
    fn ports_handed_out_are_distinct_and_outside_the_ephemeral_range() {
        let ports: Vec<u16> = (0..50).map(|_| free_port()).collect();
        let mut unique = ports.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), ports.len(), "{ports:?}");
        assert!(
            ports.iter().all(|p| (20000..32000).contains(p)),
            "{ports:?}"
        );
    }
}
