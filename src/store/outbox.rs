//! The on-disk outbox of messages that must reach the broker (QoS 1 events): each message is
//! written to `DIR/NNNNNNNNNNNN.msg` (through the one atomic write) before it is handed to the
//! MQTT client, and removed only when the broker has acknowledged it. A broker outage, a
//! restart of the appliance or a power cut therefore loses no event: whatever is in the outbox
//! at start is sent again, oldest first, with its original id, so a consumer can drop a
//! duplicate by id.
//!
//! Sequence numbers only grow: the appliance core issues them, and the last one stored is kept
//! in `DIR/seq`, so ids stay unique across restarts even when the outbox was empty. Ids also
//! carry the outbox's epoch (`DIR/epoch`, 8 hex digits drawn at random): a new state
//! directory, or a counter that was lost or corrupted, draws a new one, so an id is never
//! issued twice over the box's life even when numbering starts again. How many messages it
//! holds at most is the core's decision (it removes the oldest of a full one).
//!
//! Must not touch: MQTT itself (the `mqtt` room sends and reports acknowledgements), which
//! message to drop.

use std::path::{Path, PathBuf};

use super::atomic_file::{sync_dir, write_atomically};

#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    #[error("outbox {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// One queued message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Queued {
    pub seq: u64,
    pub topic: String,
    pub payload: Vec<u8>,
}

#[derive(Debug)]
pub struct Outbox {
    dir: PathBuf,
    last_seq: u64,
    epoch: String,
    /// Why a new epoch was drawn at this open (a new outbox, a lost counter).
    epoch_note: Option<(EpochNote, String)>,
}

/// Why the outbox drew a new epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpochNote {
    /// A new outbox (or one from before epochs): nothing was lost.
    New,
    /// The counter could not be read: numbers may restart, the new epoch keeps ids unique.
    CounterLost,
}

/// The files of the outbox directory that are not messages.
const SEQ_FILE: &str = "seq";
const EPOCH_FILE: &str = "epoch";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutboxError + '_ {
    move |source| OutboxError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Where files that are not queued messages are moved, inside the outbox directory.
pub const QUARANTINE_DIR: &str = "quarantine";

/// The topic and payload of one outbox file, or why it is not one.
fn parse_message(
    path: &Path,
    topic_ok: &impl Fn(&str) -> bool,
) -> Result<(String, Vec<u8>), String> {
    let bytes = crate::store::read_file::read_bytes(path).map_err(|e| e.to_string())?;
    parse_message_bytes(&bytes, topic_ok)
}

/// The topic and payload of an outbox file's bytes (the topic line, a newline, the payload),
/// or why they are not a queued message of a topic `topic_ok` takes.
pub fn parse_message_bytes(
    bytes: &[u8],
    topic_ok: &impl Fn(&str) -> bool,
) -> Result<(String, Vec<u8>), String> {
    let nl = bytes
        .iter()
        .position(|&b| b == b'\n')
        .ok_or("no topic line")?;
    let topic = std::str::from_utf8(&bytes[..nl]).map_err(|_| "the topic is not UTF-8")?;
    if !topic_ok(topic) {
        return Err(format!(
            "the topic \"{}\" is not this box's events topic",
            topic.escape_debug()
        ));
    }
    Ok((topic.to_string(), bytes[nl + 1..].to_vec()))
}

fn is_epoch(text: &str) -> bool {
    text.len() == 8
        && text
            .bytes()
            .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
}

/// 8 random hex digits from the kernel; should it not answer, the clock and the process id
/// (unique enough with the device id beside them).
fn draw_epoch() -> String {
    use std::io::Read;
    let mut bytes = [0u8; 4];
    let random = std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut bytes));
    if random.is_err() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        bytes = ((nanos ^ (u64::from(std::process::id()) << 32)) as u32).to_le_bytes();
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl Outbox {
    /// Opens (creating) the outbox in `dir`.
    pub fn open(dir: &Path) -> Result<Outbox, OutboxError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut outbox = Outbox {
            dir: dir.to_path_buf(),
            last_seq: 0,
            epoch: String::new(),
            epoch_note: None,
        };
        let seq_path = dir.join(SEQ_FILE);
        // None: no counter yet; Some(None): a counter that does not read.
        let stored = match std::fs::read(&seq_path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => Some(Err(e.to_string())),
            Ok(bytes) => Some(
                std::str::from_utf8(&bytes)
                    .ok()
                    .and_then(|s| s.trim().parse::<u64>().ok())
                    .ok_or_else(|| "not a number".to_string()),
            ),
        };
        let newest_file = outbox.sequence_numbers()?.last().copied().unwrap_or(0);
        outbox.last_seq = match &stored {
            Some(Ok(n)) => (*n).max(newest_file),
            _ => newest_file,
        };
        let epoch_path = dir.join(EPOCH_FILE);
        let epoch = std::fs::read_to_string(&epoch_path)
            .ok()
            .map(|s| s.trim().to_string())
            .filter(|s| is_epoch(s));
        let lost = match (&epoch, &stored) {
            (_, Some(Err(why))) => Some(why.clone()),
            // An epoch without its counter: the counter was deleted.
            (Some(_), None) => Some("missing".to_string()),
            _ => None,
        };
        outbox.epoch = match (epoch, lost) {
            (Some(epoch), None) => epoch,
            (old, lost) => {
                let fresh = draw_epoch();
                outbox.epoch_note = Some(match lost {
                    Some(why) => (
                        EpochNote::CounterLost,
                        format!(
                            "{}: {why}; event numbers may start again, so ids go on under a new epoch {fresh}{}",
                            seq_path.display(),
                            old.map_or(String::new(), |o| format!(" (was {o})"))
                        ),
                    ),
                    None => (EpochNote::New, format!("event ids under the new epoch {fresh}")),
                });
                // Durable before any id of it is issued, with a counter beside it (an epoch
                // without one means a lost counter at the next open).
                if !matches!(stored, Some(Ok(_))) {
                    write_atomically(&seq_path, outbox.last_seq.to_string().as_bytes())
                        .map_err(io(&seq_path))?;
                }
                write_atomically(&epoch_path, fresh.as_bytes()).map_err(io(&epoch_path))?;
                fresh
            }
        };
        Ok(outbox)
    }

    /// The last sequence number stored (0 for a new outbox).
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// The epoch of the ids issued from this outbox: 8 hex digits.
    pub fn epoch(&self) -> &str {
        &self.epoch
    }

    /// Why this open drew a new epoch, in words for the log.
    pub fn epoch_note(&self) -> Option<&(EpochNote, String)> {
        self.epoch_note.as_ref()
    }

    fn path_of(&self, seq: u64) -> PathBuf {
        self.dir.join(format!("{seq:012}.msg"))
    }

    fn sequence_numbers(&self) -> Result<Vec<u64>, OutboxError> {
        let mut seqs: Vec<u64> = std::fs::read_dir(&self.dir)
            .map_err(io(&self.dir))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.strip_suffix(".msg")?.parse::<u64>().ok()
            })
            .collect();
        seqs.sort_unstable();
        Ok(seqs)
    }

    /// Queues a message under `seq` (the core's number, larger than any stored before);
    /// durable when this returns: the number first (so it is never issued again, even once the
    /// message is acknowledged and removed), then the message.
    pub fn push(&mut self, seq: u64, topic: &str, payload: &[u8]) -> Result<(), OutboxError> {
        if seq > self.last_seq {
            let path = self.dir.join(SEQ_FILE);
            write_atomically(&path, seq.to_string().as_bytes()).map_err(io(&path))?;
            self.last_seq = seq;
        }
        // The file: the topic on the first line, then the payload bytes as they are.
        let mut bytes = Vec::with_capacity(topic.len() + 1 + payload.len());
        bytes.extend_from_slice(topic.as_bytes());
        bytes.push(b'\n');
        bytes.extend_from_slice(payload);
        let path = self.path_of(seq);
        write_atomically(&path, &bytes).map_err(io(&path))
    }

    /// Every queued message, oldest first. A file that is not one — it cannot be read, has no
    /// topic line, or names a topic `topic_ok` refuses (the outbox holds only the box's own
    /// events) — and any other file in the directory but `seq` are moved aside into
    /// `quarantine/` so they can neither block the queue nor be published; the second list
    /// says what was moved and why.
    pub fn pending(
        &self,
        topic_ok: impl Fn(&str) -> bool,
    ) -> Result<(Vec<Queued>, Vec<String>), OutboxError> {
        let mut out = Vec::new();
        let mut moved = Vec::new();
        for entry in std::fs::read_dir(&self.dir).map_err(io(&self.dir))? {
            let entry = entry.map_err(io(&self.dir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name == SEQ_FILE || name == EPOCH_FILE || name == QUARANTINE_DIR {
                continue;
            }
            let seq = name
                .strip_suffix(".msg")
                .filter(|n| n.len() == 12)
                .and_then(|n| n.parse::<u64>().ok());
            let problem = match seq {
                None => Some("not an outbox file (NNNNNNNNNNNN.msg)".to_string()),
                Some(seq) => match parse_message(&entry.path(), &topic_ok) {
                    Ok((topic, payload)) => {
                        out.push(Queued {
                            seq,
                            topic,
                            payload,
                        });
                        None
                    }
                    Err(why) => Some(why),
                },
            };
            if let Some(why) = problem {
                moved.push(self.quarantine(&entry.path(), &name, &why)?);
            }
        }
        out.sort_unstable_by_key(|q| q.seq);
        Ok((out, moved))
    }

    /// Moves `path` into `quarantine/`; says what and why.
    fn quarantine(&self, path: &Path, name: &str, why: &str) -> Result<String, OutboxError> {
        let dir = self.dir.join(QUARANTINE_DIR);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let to = dir.join(name);
        std::fs::rename(path, &to).map_err(io(path))?;
        sync_dir(&self.dir).map_err(io(&self.dir))?;
        Ok(format!(
            "{}: {why}; moved to {}",
            path.display(),
            to.display()
        ))
    }

    /// Removes a message the broker acknowledged.
    pub fn ack(&mut self, seq: u64) -> Result<(), OutboxError> {
        let path = self.path_of(seq);
        match std::fs::remove_file(&path) {
            Ok(()) => sync_dir(&self.dir).map_err(io(&self.dir)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&path)(e)),
        }
    }

    pub fn len(&self) -> Result<usize, OutboxError> {
        Ok(self.sequence_numbers()?.len())
    }

    pub fn is_empty(&self) -> Result<bool, OutboxError> {
        Ok(self.len()? == 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cw-outbox-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn queued_messages_survive_a_reopen_until_acknowledged() {
        let dir = scratch("reopen");
        let mut o = Outbox::open(&dir).unwrap();
        for i in 0..3u64 {
            o.push(
                i + 1,
                "cellwatch/a/events",
                format!("{{\"n\":{i}}}").as_bytes(),
            )
            .unwrap();
        }
        o.ack(2).unwrap();
        drop(o);
        let mut o = Outbox::open(&dir).unwrap();
        let (p, moved) = o.pending(|_| true).unwrap();
        assert!(moved.is_empty());
        assert_eq!(p.iter().map(|q| q.seq).collect::<Vec<_>>(), vec![1, 3]);
        assert_eq!(p[1].payload, b"{\"n\":2}");
        assert_eq!(p[0].topic, "cellwatch/a/events");
        // The last number stays known after a reopen, even once everything is acknowledged.
        o.ack(1).unwrap();
        o.ack(3).unwrap();
        drop(o);
        let o = Outbox::open(&dir).unwrap();
        assert_eq!(o.last_seq(), 3);
        assert!(o.is_empty().unwrap());
    }

    /// Issue 17, defect 7: a new outbox and a lost counter each draw a new epoch; a kept
    /// counter keeps it.
    #[test]
    fn a_lost_counter_draws_a_new_epoch_and_a_kept_one_keeps_it() {
        let dir = scratch("epoch");
        let mut o = Outbox::open(&dir).unwrap();
        let first = o.epoch().to_string();
        assert!(is_epoch(&first), "{first}");
        assert_eq!(o.epoch_note().map(|n| n.0), Some(EpochNote::New));
        o.push(1, "cellwatch/a/events", b"{}").unwrap();
        o.ack(1).unwrap();
        drop(o);
        let o = Outbox::open(&dir).unwrap();
        assert_eq!(o.epoch(), first);
        assert!(o.epoch_note().is_none());
        drop(o);
        std::fs::write(dir.join(SEQ_FILE), b"\x00garbage").unwrap();
        let o = Outbox::open(&dir).unwrap();
        assert_ne!(o.epoch(), first);
        let (kind, note) = o.epoch_note().unwrap();
        assert_eq!(*kind, EpochNote::CounterLost);
        assert!(
            note.contains("seq: not a number") && note.contains(&first),
            "{note}"
        );
        assert_eq!(o.last_seq(), 0);
        let second = o.epoch().to_string();
        drop(o);
        // The new epoch is stored: the same again at the next open.
        std::fs::write(dir.join(SEQ_FILE), b"4").unwrap();
        assert_eq!(Outbox::open(&dir).unwrap().epoch(), second);
        // A counter deleted beside its epoch is lost too.
        std::fs::remove_file(dir.join(SEQ_FILE)).unwrap();
        let o = Outbox::open(&dir).unwrap();
        assert_ne!(o.epoch(), second);
        assert!(o.epoch_note().unwrap().1.contains("seq: missing"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn files_that_are_not_queued_events_are_moved_aside_and_the_queue_goes_on() {
        let dir = scratch("quarantine");
        let mut o = Outbox::open(&dir).unwrap();
        o.push(1, "cellwatch/a/events", b"{\"id\":1}").unwrap();
        o.push(3, "cellwatch/a/events", b"{\"id\":3}").unwrap();
        std::fs::write(dir.join("000000000002.msg"), b"#\nx").unwrap();
        std::fs::write(dir.join("000000000004.msg"), b"no topic line").unwrap();
        std::fs::write(dir.join("000000000005.msg"), b"other/box/events\n{}").unwrap();
        std::fs::write(dir.join("junk"), b"junk").unwrap();
        let own = |t: &str| t == "cellwatch/a/events";
        let (queued, moved) = o.pending(own).unwrap();
        let seqs: Vec<u64> = queued.iter().map(|q| q.seq).collect();
        assert_eq!(seqs, [1, 3]);
        assert_eq!(moved.len(), 4, "{moved:?}");
        assert!(moved
            .iter()
            .any(|m| m.contains("junk") && m.contains("not an outbox file")));
        assert!(moved
            .iter()
            .any(|m| m.contains("000000000004.msg") && m.contains("no topic line")));
        assert!(moved
            .iter()
            .any(|m| m.contains("000000000005.msg") && m.contains("not this box's events topic")));
        for name in [
            "junk",
            "000000000002.msg",
            "000000000004.msg",
            "000000000005.msg",
        ] {
            assert!(dir.join(QUARANTINE_DIR).join(name).is_file(), "{name}");
            assert!(!dir.join(name).exists(), "{name}");
        }
        // Nothing is moved twice; the queue reads the same after a reopen.
        let o = Outbox::open(&dir).unwrap();
        let (queued, moved) = o.pending(own).unwrap();
        assert_eq!(queued.len(), 2);
        assert!(moved.is_empty(), "{moved:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
