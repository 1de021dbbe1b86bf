//! A rendered camera (`sim:`) on a thread of its own, named [`RENDER_THREAD_NAME`], as a real
//! camera's frames come from its driver: `next_frame` asks the thread for a frame and waits for
//! it. The frame shows what the wrapped source shows at the moment of the request (a `sim:`
//! source reads the robot's joints then), so the wrapper changes where the pixels are made, not
//! which.
//!
//! Why: a box's camera costs the box nothing to render. Under a CPU quota that stands for the
//! box (`scripts/cpu-quota.sh --outside sim-render`), the thread of this name is moved out of
//! the quota, so the rendering is charged to the world outside the box, not to cellwatch.
//!
//! Owns: the thread and the two frame buffers it swaps with the caller. Must not touch: what
//! the frames show (the wrapped source's business).

use std::sync::mpsc::{self, Receiver, SyncSender};
use std::thread::{self, JoinHandle};

use super::{CaptureError, Frame, FrameSource};

/// The render thread's name, as `ps -L` and `/proc/PID/task/TID/comm` show it.
pub const RENDER_THREAD_NAME: &str = "sim-render";

type Reply = Result<Option<Frame>, CaptureError>;

/// A source whose frames another source renders on [`RENDER_THREAD_NAME`].
pub struct RenderThread {
    /// Requests: the caller's spare frame, for the thread to fill and send back.
    requests: Option<SyncSender<Frame>>,
    replies: Receiver<Reply>,
    frame: Frame,
    /// A buffer the next request carries (None while a request is out or after an error).
    spare: Option<Frame>,
    describe: String,
    opened: String,
    /// The source's own answer, taken before it moved onto the thread.
    on_wall_clock: bool,
    worker: Option<JoinHandle<()>>,
}

impl RenderThread {
    /// Moves `source` onto a new render thread. Fails only when the thread cannot be started.
    pub fn spawn(source: Box<dyn FrameSource + Send>) -> Result<RenderThread, CaptureError> {
        let (describe, opened) = (source.describe(), source.opened());
        let on_wall_clock = source.on_wall_clock();
        let (requests, inbox) = mpsc::sync_channel::<Frame>(1);
        let (outbox, replies) = mpsc::sync_channel::<Reply>(1);
        let worker = thread::Builder::new()
            .name(RENDER_THREAD_NAME.into())
            .spawn(move || serve(source, inbox, outbox))
            .map_err(|e| CaptureError::Spec {
                spec: describe.clone(),
                message: format!("cannot start the render thread: {e}"),
            })?;
        Ok(RenderThread {
            requests: Some(requests),
            replies,
            frame: Frame::empty(),
            spare: Some(Frame::empty()),
            describe,
            opened,
            on_wall_clock,
            worker: Some(worker),
        })
    }

    fn gone(&self) -> CaptureError {
        CaptureError::Spec {
            spec: self.describe.clone(),
            message: "the render thread has stopped".into(),
        }
    }
}

/// The thread: one frame per request, until the wrapper is dropped.
fn serve(
    mut source: Box<dyn FrameSource + Send>,
    inbox: Receiver<Frame>,
    outbox: SyncSender<Reply>,
) {
    while let Ok(mut buffer) = inbox.recv() {
        let reply = match source.next_frame() {
            Ok(Some(frame)) => {
                buffer.index = frame.index;
                buffer.image.clone_from(&frame.image);
                buffer.origin.clone_from(&frame.origin);
                Ok(Some(buffer))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(e),
        };
        if outbox.send(reply).is_err() {
            return;
        }
    }
}

impl FrameSource for RenderThread {
    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        let spare = self.spare.take().unwrap_or_else(Frame::empty);
        let sent = self
            .requests
            .as_ref()
            .is_some_and(|r| r.send(spare).is_ok());
        if !sent {
            return Err(self.gone());
        }
        match self.replies.recv() {
            Ok(Ok(Some(mut frame))) => {
                std::mem::swap(&mut frame, &mut self.frame);
                self.spare = Some(frame);
                Ok(Some(&self.frame))
            }
            Ok(Ok(None)) => Ok(None),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(self.gone()),
        }
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn opened(&self) -> String {
        self.opened.clone()
    }

    fn on_wall_clock(&self) -> bool {
        self.on_wall_clock
    }
}

impl Drop for RenderThread {
    fn drop(&mut self) {
        // Closing the request channel ends the thread's loop after its current frame.
        self.requests = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::GreyImage;

    /// Three frames, each filled with its number, on whichever thread asks; then the end.
    struct Counting {
        next: u8,
        frame: Frame,
    }

    impl FrameSource for Counting {
        fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
            if self.next == 3 {
                return Ok(None);
            }
            let name = thread::current().name().unwrap_or("").to_string();
            self.frame.image = GreyImage::filled(4, 2, self.next);
            self.frame.index = self.next as u64;
            self.frame
                .set_origin(format_args!("frame {} on {name}", self.next));
            self.next += 1;
            Ok(Some(&self.frame))
        }

        fn describe(&self) -> String {
            "counting".into()
        }
    }

    #[test]
    fn frames_come_in_order_from_the_named_thread_and_the_end_is_the_end() {
        let inner = Counting {
            next: 0,
            frame: Frame::empty(),
        };
        let mut source = RenderThread::spawn(Box::new(inner)).unwrap();
        assert_eq!(source.describe(), "counting");
        assert!(
            !source.on_wall_clock(),
            "the inner source's answer, not the thread's"
        );
        for k in 0..3u8 {
            let f = source.next_frame().unwrap().unwrap();
            assert_eq!(f.index, k as u64);
            assert_eq!(f.image.get(3, 1), k);
            assert_eq!(f.origin, format!("frame {k} on {RENDER_THREAD_NAME}"));
        }
        assert!(source.next_frame().unwrap().is_none());
        drop(source); // joins the thread: the test would hang if it did not end
    }
}
