//! The appliance's steady state allocates nothing per frame: a counting global allocator
//! (counting only on the thread that asks) around `FrameWork::frame`, the loop's whole
//! per-frame work after the frame is in hand (frame pipeline on its tracked path, the usable
//! poses as the monitor's view, the monitor's step, the appliance's bookkeeping), on the demo
//! cell rendered by its `sim:` scenario. The frame source is outside the count: a camera
//! source refills its buffer, the renderer of the virtual cell draws a new image. The second
//! test adds a Sparkplug B edge node, born on a real broker: it is updated after every step,
//! and its numbers change every frame (not due for an hour, they are only compared).

use std::path::Path;
use std::time::{Duration, Instant};

use crate::broker::{Broker, Subscriber};

use cellwatch::alloc_count::{allocations_during, CountingAllocator};
use cellwatch::app::appliance::Appliance;
use cellwatch::app::live_view;
use cellwatch::app::run::{appliance_options, open_source, FrameWork};
use cellwatch::app::sparkplug_edge::SparkplugEdge;
use cellwatch::appliance::Now;
use cellwatch::config::run::RunConfig;
use cellwatch::mqtt::link::{BrokerUrl, LinkOptions};
use cellwatch::vision::{FramePath, GreyImage};
use cellwatch::web::live::LiveView;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// The demo's run config without MQTT, its state in `state_dir`, its retained states renewed
/// hourly (a renewal is a publication, which allocates its payload); with `sparkplug_port`,
/// `[mqtt]` and `[sparkplug]` on that broker, the numbers sent hourly.
fn demo_config(state_dir: &Path, sparkplug_port: Option<u16>) -> RunConfig {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    let text = std::fs::read_to_string(demo.join("run.toml")).unwrap();
    let (head, rest) = text.split_once("\n[mqtt]").unwrap();
    let (_, monitor) = rest.split_once("\n[monitor]").unwrap();
    let head = head.replace(
        "state_dir = \"../target/demo/state\"",
        &format!("state_dir = \"{}\"", state_dir.display()),
    );
    let mut text = format!(
        "{head}[monitor]\nstate_interval_s = 3600.0\n{}",
        monitor.replace("state_interval_s", "# state_interval_s")
    );
    if let Some(port) = sparkplug_port {
        text.push_str(&format!(
            "\n[mqtt]\nurl = \"mqtt://127.0.0.1:{port}\"\n\n[sparkplug]\ngroup_id = \"plant\"\ndata_interval_s = 3600.0\n"
        ));
    }
    RunConfig::from_toml_str(&text, &demo.join("run.toml")).unwrap()
}

#[test]
fn the_steady_state_frame_loop_allocates_nothing() {
    count_the_steady_state_allocations("steady-state", None);
}

#[test]
fn the_steady_state_frame_loop_allocates_nothing_with_a_born_sparkplug_edge_node() {
    let broker = Broker::start("steady-state-sparkplug-broker");
    let births = Subscriber::start(broker.port, "spBv1.0/#");
    count_the_steady_state_allocations("steady-state-sparkplug", Some((&broker, &births)));
}

fn count_the_steady_state_allocations(name: &str, sparkplug: Option<(&Broker, &Subscriber)>) {
    // The counter sees this thread's allocations.
    let (_, one) = allocations_during(|| drop(std::hint::black_box(Vec::<u8>::with_capacity(8))));
    assert_eq!(one, 1);

    let dir = crate::support::scratch_dir(name);
    let config = demo_config(&dir, sparkplug.map(|(b, _)| b.port));
    let mut app =
        Appliance::open(&config.state_dir, appliance_options(&config), None, None).unwrap();
    if let Some((broker, births)) = sparkplug {
        let base = LinkOptions {
            url: BrokerUrl::parse(&broker.url()).unwrap(),
            client_id: "steady".into(),
            credentials: None,
            tls: None,
            keep_alive: Duration::from_secs(30),
            last_will: None,
            queue: 64,
            drop_unsent_on_disconnect: false,
        };
        let sp = config.sparkplug.as_ref().unwrap();
        app.attach_sparkplug(SparkplugEdge::start(&config, sp, &base).unwrap());
        // Served until the births are out: from then on the node is born and compares.
        let deadline = Instant::now() + Duration::from_secs(30);
        while births
            .wait_for(
                |r| r.topic.starts_with("spBv1.0/plant/DBIRTH/"),
                Duration::ZERO,
            )
            .is_none()
        {
            assert!(Instant::now() < deadline, "no births within 30 s");
            app.service_link(
                Duration::from_millis(50),
                Now {
                    monitor_s: 0.0,
                    unix_s: 1.8e9,
                },
            )
            .unwrap();
        }
    }
    let mut work = FrameWork::new(&config).unwrap();
    // The live view's slot attached and watched (a snapshot asked for): every frame is then
    // copied into it, through reused buffers.
    let view = LiveView::new(live_view::setup(&config, "run"));
    view.demand();
    work.attach_live(view.clone());
    let mut source = open_source(&config, &Default::default()).unwrap();
    // Frames 0..58 (5.8 s; the demo pushes its fixture at 6 s).
    let frames: Vec<GreyImage> = (0..58)
        .map(|_| source.next_frame().unwrap().unwrap().image.clone())
        .collect();
    // Warm up: every reference established (events, stored layouts), tracking in place.
    let at = |s: f64| Now {
        monitor_s: s,
        unix_s: 1.8e9 + s,
    };
    let mut quiet = 0;
    let mut k = 0;
    while quiet < 10 || k < 30 {
        assert!(k < 40, "the references were not established in {k} frames");
        let report = work
            .frame(&mut app, &frames[k], at(k as f64 / 10.0))
            .unwrap()
            .unwrap();
        quiet = if report.events == 0 { quiet + 1 } else { 0 };
        k += 1;
    }
    let (mut total, mut tracked) = (0, 0);
    for (n, image) in frames.iter().enumerate().skip(k) {
        let (report, allocations) =
            allocations_during(|| work.frame(&mut app, image, at(n as f64 / 10.0)));
        let report = report.unwrap().unwrap();
        assert_eq!(report.events, 0, "frame {n}");
        total += allocations;
        if work.pipeline().last_path() == FramePath::Tracked {
            tracked += 1;
        }
        assert_eq!(
            allocations,
            0,
            "frame {n} ({:?}): {allocations} heap allocations",
            work.pipeline().last_path()
        );
    }
    assert!(tracked >= 10, "only {tracked} tracked frames");
    assert_eq!(total, 0);
    // The slot holds the last frame handed over.
    let handed = view.with_frame(|f| (f.seq, f.image.width(), f.observation.markers.len()));
    assert_eq!(view.frames() as usize, frames.len());
    assert!(handed.0 > 0);
    assert_eq!(handed.1, 1280);
    assert!(handed.2 > 0);
}
