//! One HTTP/1.1 exchange on a connection: the request head read within a deadline and parsed
//! (httparse), the response written within a deadline, the connection closed. Owns the
//! limits of a request; knows nothing of the routes.
//!
//! Why one request per connection (`Connection: close`): a worker is then never held by an
//! idle keep-alive client, so the bound on workers is a bound on time too.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream};
use std::time::{Duration, Instant};

/// The largest request head accepted, bytes.
pub const MAX_HEAD_BYTES: usize = 8 * 1024;
/// The whole request head must arrive within this.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(2);
/// The whole response must be taken within this.
pub const RESPONSE_TIMEOUT: Duration = Duration::from_secs(10);

/// A parsed request: what the routes need.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    pub method: String,
    pub path: String,
    pub query: Option<String>,
    pub authorization: Option<String>,
}

impl Request {
    /// A query parameter's value (no percent-decoding: the values the view reads, a token,
    /// are URL-safe by the config's rule).
    pub fn query_param(&self, name: &str) -> Option<&str> {
        self.query
            .as_deref()?
            .split('&')
            .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
            .find(|(k, _)| *k == name)
            .map(|(_, v)| v)
    }
}

/// Why no request came.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RequestError {
    /// The client closed before a whole head (nothing to answer).
    Closed,
    /// Not a whole head within [`REQUEST_TIMEOUT`]: 408.
    Timeout,
    /// Larger than [`MAX_HEAD_BYTES`]: 431.
    TooLarge,
    /// Not HTTP: 400.
    Malformed(String),
}

/// Reads and parses one request head.
pub fn read_request(stream: &mut TcpStream) -> Result<Request, RequestError> {
    let deadline = Instant::now() + REQUEST_TIMEOUT;
    let mut buf = [0u8; MAX_HEAD_BYTES];
    let mut len = 0;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(RequestError::Timeout);
        }
        // A deadline for the whole head, not per read: a client sending a byte a second
        // must not hold the worker for ever.
        if stream.set_read_timeout(Some(left)).is_err() {
            return Err(RequestError::Closed);
        }
        if len == buf.len() {
            return Err(RequestError::TooLarge);
        }
        match stream.read(&mut buf[len..]) {
            Ok(0) => return Err(RequestError::Closed),
            Ok(n) => len += n,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return Err(RequestError::Timeout)
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => return Err(RequestError::Closed),
        }
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf[..len]) {
            Ok(httparse::Status::Partial) => continue,
            Ok(httparse::Status::Complete(_)) => {
                let target = req.path.unwrap_or("/");
                let (path, query) = match target.split_once('?') {
                    Some((p, q)) => (p.to_string(), Some(q.to_string())),
                    None => (target.to_string(), None),
                };
                let authorization = req
                    .headers
                    .iter()
                    .find(|h| h.name.eq_ignore_ascii_case("authorization"))
                    .map(|h| String::from_utf8_lossy(h.value).into_owned());
                return Ok(Request {
                    method: req.method.unwrap_or("").to_string(),
                    path,
                    query,
                    authorization,
                });
            }
            Err(httparse::Error::TooManyHeaders) => return Err(RequestError::TooLarge),
            Err(e) => return Err(RequestError::Malformed(e.to_string())),
        }
    }
}

/// A response to send.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub content_type: &'static str,
    pub body: std::sync::Arc<Vec<u8>>,
    /// Extra header lines, each without its line end.
    pub headers: Vec<String>,
}

impl Response {
    pub fn new(status: u16, content_type: &'static str, body: Vec<u8>) -> Response {
        Response {
            status,
            content_type,
            body: std::sync::Arc::new(body),
            headers: Vec::new(),
        }
    }

    /// A plain-text answer (errors): the reason and a line end.
    pub fn text(status: u16, message: &str) -> Response {
        Response::new(
            status,
            "text/plain; charset=utf-8",
            format!("{message}\n").into_bytes(),
        )
    }

    pub fn with_header(mut self, line: String) -> Response {
        self.headers.push(line);
        self
    }
}

pub fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        _ => "Unknown",
    }
}

/// Writes `response` (its body left out for HEAD) within [`RESPONSE_TIMEOUT`] and closes the
/// sending side. Errors (a client gone, too slow) end the exchange; there is no one to tell.
pub fn write_response(stream: &mut TcpStream, response: &Response, head_only: bool) {
    let deadline = Instant::now() + RESPONSE_TIMEOUT;
    let mut head = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nConnection: close\r\n",
        response.status,
        reason(response.status),
        response.content_type,
        response.body.len()
    );
    for h in &response.headers {
        head.push_str(h);
        head.push_str("\r\n");
    }
    head.push_str("\r\n");
    let body: &[u8] = if head_only { &[] } else { &response.body };
    let parts: [&[u8]; 2] = [head.as_bytes(), body];
    'parts: for part in parts {
        for chunk in part.chunks(64 * 1024) {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || stream.set_write_timeout(Some(left)).is_err() {
                break 'parts;
            }
            if stream.write_all(chunk).is_err() {
                break 'parts;
            }
        }
    }
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
}

/// After the response: take what the client still sends (briefly), so closing does not reset
/// the connection under a response it has not read yet.
pub fn drain(stream: &mut TcpStream, within: Duration) {
    let _ = stream.set_read_timeout(Some(within));
    let mut sink = [0u8; 1024];
    let until = Instant::now() + within;
    while Instant::now() < until {
        match stream.read(&mut sink) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
    }
}
