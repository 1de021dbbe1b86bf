//! The optional live view (`[web]`, docs/interfaces.md 3.13): a read-only HTTP server beside
//! the frame loop. Owns the listener, the bounded workers, the routes and the token check;
//! `live` owns the slot the frame loop fills, `page` the HTML, `state` the JSON, `metrics`
//! the Prometheus text, `snapshot` the overlays and the encoding, `http` one exchange.
//!
//! Bounds, so that no client can slow the box: [`WORKERS`] threads answer; accepted
//! connections wait in a queue of [`QUEUE`]; a connection beyond that is answered 503 at
//! once by the accepting thread. A request head must arrive within 2 s and a response be
//! taken within 10 s (`http`), one request per connection. The frame loop never waits on any
//! of it (`live`).
//!
//! Must not touch: the appliance's decisions (the view only reads), the frame loop's thread.
//! The decision core never imports this room; `app` wires it.

pub mod http;
pub mod live;
pub mod metrics;
pub mod page;
pub mod snapshot;
pub mod state;

use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use http::{Request, RequestError, Response};
use live::LiveView;
use snapshot::{Format, SnapshotCache};

/// Threads that answer requests.
pub const WORKERS: usize = 4;
/// Accepted connections waiting for a worker; one more is answered 503.
pub const QUEUE: usize = 16;
/// Connections answered 503 and waiting to be closed.
const CLOSING: usize = 64;

/// What the server is started with.
#[derive(Debug, Clone)]
pub struct WebOptions {
    pub listen: SocketAddr,
    /// Every request must carry it (`Authorization: Bearer <token>` or `?token=`).
    pub token: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum WebError {
    #[error("[web] listen {addr}: cannot listen: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("[web]: cannot start a thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// The running server; dropping it stops accepting (workers finish their exchange and end).
#[derive(Debug)]
pub struct WebServer {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
}

/// What the workers share.
struct Shared {
    view: Arc<LiveView>,
    token: Option<String>,
    snapshots: SnapshotCache,
}

impl WebServer {
    /// Listens on `options.listen` and starts the threads.
    pub fn start(options: WebOptions, view: Arc<LiveView>) -> Result<WebServer, WebError> {
        let listener = TcpListener::bind(options.listen).map_err(|source| WebError::Bind {
            addr: options.listen,
            source,
        })?;
        let addr = listener.local_addr().map_err(|source| WebError::Bind {
            addr: options.listen,
            source,
        })?;
        let shared = Arc::new(Shared {
            view,
            token: options.token,
            snapshots: SnapshotCache::default(),
        });
        let (tx, rx) = mpsc::sync_channel::<TcpStream>(QUEUE);
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..WORKERS {
            let rx = rx.clone();
            let shared = shared.clone();
            std::thread::Builder::new()
                .name(format!("web-{i}"))
                .spawn(move || worker(&rx, &shared))
                .map_err(WebError::Thread)?;
        }
        let (close_tx, close_rx) = mpsc::sync_channel::<TcpStream>(CLOSING);
        std::thread::Builder::new()
            .name("web-close".into())
            .spawn(move || closer(close_rx))
            .map_err(WebError::Thread)?;
        let stop = Arc::new(AtomicBool::new(false));
        let accept = {
            let stop = stop.clone();
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("web-accept".into())
                .spawn(move || accept_loop(listener, tx, close_tx, &stop, &shared))
                .map_err(WebError::Thread)?
        };
        Ok(WebServer {
            addr,
            stop,
            accept: Some(accept),
        })
    }

    /// The address it listens on (the port chosen when `listen` gave port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for WebServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accepting thread with one connection of our own.
        let mut wake = self.addr;
        if wake.ip().is_unspecified() {
            wake.set_ip(match wake {
                SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
            });
        }
        let _ = TcpStream::connect_timeout(&wake, Duration::from_millis(200));
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

fn accept_loop(
    listener: TcpListener,
    tx: SyncSender<TcpStream>,
    close_tx: SyncSender<TcpStream>,
    stop: &AtomicBool,
    shared: &Shared,
) {
    for stream in listener.incoming() {
        if stop.load(Ordering::SeqCst) {
            return;
        }
        let Ok(stream) = stream else {
            // Out of file descriptors and the like: give the others a moment to finish.
            std::thread::sleep(Duration::from_millis(20));
            continue;
        };
        let _ = stream.set_nodelay(true);
        match tx.try_send(stream) {
            Ok(()) => {}
            Err(TrySendError::Full(mut stream)) => {
                shared.view.requests.busy.fetch_add(1, Ordering::Relaxed);
                // A small answer fits the socket's buffer: the write does not wait on the client.
                let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
                let busy = Response::text(503, "busy: every worker is taken; try again")
                    .with_header("Retry-After: 1".into());
                http::write_response(&mut stream, &busy, false);
                // Closed later, off this thread (see `closer`); dropped now when that is full.
                let _ = close_tx.try_send(stream);
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}

/// Closes the connections answered 503 once their clients had a moment to read the answer
/// (closing with their request unread would reset the connection under it).
fn closer(rx: Receiver<TcpStream>) {
    for mut stream in rx {
        http::drain(&mut stream, Duration::from_millis(100));
        let _ = stream.shutdown(Shutdown::Both);
    }
}

fn worker(rx: &Mutex<Receiver<TcpStream>>, shared: &Shared) {
    loop {
        let next = rx.lock().unwrap_or_else(|p| p.into_inner()).recv();
        let Ok(mut stream) = next else { return };
        let (response, head_only) = match http::read_request(&mut stream) {
            Ok(request) => {
                let head_only = request.method == "HEAD";
                // A bug in a route must cost one answer, not a worker.
                let response = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    answer(shared, &request)
                }))
                .unwrap_or_else(|_| Response::text(500, "internal error"));
                (response, head_only)
            }
            Err(RequestError::Closed) => continue,
            Err(RequestError::Timeout) => (
                Response::text(408, "the request did not arrive within 2 s"),
                false,
            ),
            Err(RequestError::TooLarge) => (
                Response::text(431, "the request head is larger than 8 KiB"),
                false,
            ),
            Err(RequestError::Malformed(why)) => (
                Response::text(400, &format!("not an HTTP/1.1 request: {why}")),
                false,
            ),
        };
        shared
            .view
            .requests
            .answered
            .fetch_add(1, Ordering::Relaxed);
        http::write_response(&mut stream, &response, head_only);
        http::drain(&mut stream, Duration::from_millis(50));
    }
}

/// Whether two byte strings are equal, in a time that does not depend on where they differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn authorized(token: &str, request: &Request) -> bool {
    let header = request
        .authorization
        .as_deref()
        .and_then(|h| h.strip_prefix("Bearer "))
        .map(str::trim);
    header.is_some_and(|t| same(t.as_bytes(), token.as_bytes()))
        || request
            .query_param("token")
            .is_some_and(|t| same(t.as_bytes(), token.as_bytes()))
}

/// The response to one request.
pub fn answer_request(
    view: &LiveView,
    snapshots: &SnapshotCache,
    token: Option<&str>,
    request: &Request,
) -> Response {
    if request.method != "GET" && request.method != "HEAD" {
        return Response::text(405, "the live view is read-only: GET or HEAD")
            .with_header("Allow: GET, HEAD".into());
    }
    if let Some(token) = token {
        if !authorized(token, request) {
            return Response::text(
                401,
                "a token is required: Authorization: Bearer <token>, or ?token=<token>",
            )
            .with_header("WWW-Authenticate: Bearer realm=\"cellwatch\"".into());
        }
    }
    match request.path.as_str() {
        "/" | "/index.html" => {
            let state = state::state_json(view);
            Response::new(
                200,
                "text/html; charset=utf-8",
                page::render(&state, request.query.as_deref()).into_bytes(),
            )
        }
        "/api/state" => {
            let state = state::state_json(view);
            let mut body = serde_json::to_vec_pretty(&state).unwrap_or_default();
            body.push(b'\n');
            Response::new(200, "application/json", body)
        }
        "/metrics" => Response::new(
            200,
            "text/plain; version=0.0.4; charset=utf-8",
            metrics::render(view).into_bytes(),
        ),
        "/snapshot.png" | "/snapshot.jpg" => {
            let format = if request.path.ends_with(".png") {
                Format::Png
            } else {
                Format::Jpeg
            };
            match snapshots.get(view, format) {
                Ok(Some(bytes)) => Response {
                    status: 200,
                    content_type: format.content_type(),
                    body: bytes,
                    headers: Vec::new(),
                },
                Ok(None) => Response::text(503, "no frame yet").with_header("Retry-After: 1".into()),
                Err(e) => Response::text(500, &e),
            }
        }
        _ => Response::text(
            404,
            "not found: the live view serves /, /api/state, /metrics, /snapshot.png and /snapshot.jpg",
        ),
    }
}

fn answer(shared: &Shared, request: &Request) -> Response {
    answer_request(
        &shared.view,
        &shared.snapshots,
        shared.token.as_deref(),
        request,
    )
}
