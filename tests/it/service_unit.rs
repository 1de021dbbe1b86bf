//! The box's service and package files: `systemd/cellwatch.service` passes `systemd-analyze
//! verify` (with the built binary as its ExecStart) and `systemd-analyze security` rates it 2.0
//! or lower; it keeps the settings the appliance relies on (notify, watchdog, the device
//! allow-list for camera and GPIO); Cargo.toml's Debian package installs the files the unit
//! names; the packaged default config and the board profiles are valid TOML.
//!
//! Where `systemd-analyze` is missing, the two systemd checks are skipped with a printed
//! reason, except under CI (`support::running_in_ci`), where a missing `systemd-analyze` fails: scripts/deps.sh
//! installs it.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support::scratch_dir;

fn repo_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(repo_file(rel)).unwrap_or_else(|e| panic!("reading {rel}: {e}"))
}

fn unit_text() -> String {
    read("systemd/cellwatch.service")
}

/// `systemd-analyze`, or None after printing why the check is skipped. Under CI a missing
/// tool is a failure.
fn systemd_analyze() -> Option<&'static str> {
    let found = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if found {
        return Some("systemd-analyze");
    }
    if crate::support::running_in_ci() {
        panic!(
            "systemd-analyze is not installed but CI is set: scripts/deps.sh installs `systemd`"
        );
    }
    eprintln!("skipped: systemd-analyze is not installed (apt-get install systemd)");
    None
}

/// A copy of the unit whose ExecStart runs the binary this test suite built.
fn unit_with_built_binary(dir: &Path) -> PathBuf {
    let text = unit_text();
    assert!(
        text.contains("ExecStart=/usr/bin/cellwatch "),
        "the unit's ExecStart must run /usr/bin/cellwatch (where the package installs it)"
    );
    let text = text.replace(
        "ExecStart=/usr/bin/cellwatch ",
        &format!("ExecStart={} ", env!("CARGO_BIN_EXE_cellwatch")),
    );
    let path = dir.join("cellwatch.service");
    std::fs::write(&path, text).unwrap();
    path
}

/// The unit's `Key=value` lines of one key, in order (comments and sections skipped).
fn values<'a>(text: &'a str, key: &str) -> Vec<&'a str> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#') && !l.starts_with(';'))
        .filter_map(|l| l.split_once('='))
        .filter(|(k, _)| k.trim() == key)
        .map(|(_, v)| v.trim())
        .collect()
}

#[test]
fn unit_passes_systemd_analyze_verify_with_the_built_binary() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = scratch_dir("service_unit_verify");
    let unit = unit_with_built_binary(&dir);
    let out = Command::new(tool)
        .arg("verify")
        .arg(&unit)
        .output()
        .expect("run systemd-analyze verify");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    // verify also reports on other units of the machine: only lines about this unit count.
    let about_unit: Vec<&str> = stderr
        .lines()
        .chain(stdout.lines())
        .filter(|l| l.contains("cellwatch.service"))
        .collect();
    eprintln!(
        "systemd-analyze verify: exit {:?}, {} line(s) about cellwatch.service",
        out.status.code(),
        about_unit.len()
    );
    assert!(
        out.status.success(),
        "systemd-analyze verify failed:\n{stdout}{stderr}"
    );
    assert!(
        about_unit.is_empty(),
        "systemd-analyze verify warns about the unit:\n{}",
        about_unit.join("\n")
    );
}

#[test]
fn unit_security_exposure_is_at_most_2_0() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = scratch_dir("service_unit_security");
    let unit = unit_with_built_binary(&dir);
    let out = Command::new(tool)
        .args(["security", "--offline=true", "--no-pager"])
        .arg(&unit)
        .output()
        .expect("run systemd-analyze security");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let line = stdout
        .lines()
        .find(|l| l.contains("Overall exposure level for cellwatch.service"))
        .unwrap_or_else(|| panic!("no overall exposure level in the output:\n{stdout}{stderr}"));
    let rating: f64 = line
        .split(':')
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("cannot read the rating from {line:?}"));
    eprintln!("systemd-analyze security: {}", line.trim());
    // The items that still count against the unit, so a change of rating can be traced.
    for l in stdout.lines().filter(|l| l.trim_start().starts_with('✗')) {
        eprintln!("  {}", l.split_whitespace().collect::<Vec<_>>().join(" "));
    }
    assert!(rating <= 2.0, "exposure {rating} is above 2.0:\n{stdout}");
}

#[test]
fn unit_keeps_the_settings_the_appliance_relies_on() {
    let text = unit_text();
    let one = |key: &str| -> String {
        let v = values(&text, key);
        assert_eq!(v.len(), 1, "{key}= must be set exactly once, found {v:?}");
        v[0].to_string()
    };
    // Readiness after the first frame, watchdog while frames are processed (src/app/service.rs).
    assert_eq!(one("Type"), "notify");
    assert_eq!(one("NotifyAccess"), "main");
    assert!(!one("WatchdogSec").is_empty());
    assert_eq!(one("Restart"), "on-failure");
    assert_eq!(
        one("ExecStart"),
        "/usr/bin/cellwatch run --config /etc/cellwatch/cellwatch.toml"
    );
    // The state and config directories the default config names.
    assert_eq!(one("StateDirectory"), "cellwatch");
    assert_eq!(one("ConfigurationDirectory"), "cellwatch");
    let config = read("packaging/cellwatch.toml");
    let config: toml::Value = toml::from_str(&config).expect("packaging/cellwatch.toml");
    assert_eq!(
        config.get("state_dir").and_then(|v| v.as_str()),
        Some("/var/lib/cellwatch"),
        "the default config's state_dir must be the unit's StateDirectory"
    );
    // Camera and GPIO reachable: the real /dev, the device groups, the four device classes.
    assert!(
        values(&text, "PrivateDevices").iter().all(|v| *v == "no"),
        "PrivateDevices= would hide /dev/video*, /dev/media*, /dev/dma_heap, /dev/gpiochip*"
    );
    assert_eq!(one("DevicePolicy"), "closed");
    let allowed = values(&text, "DeviceAllow");
    for class in [
        "char-video4linux",
        "char-media",
        "char-dma_heap",
        "char-gpiochip",
    ] {
        assert!(
            allowed.iter().any(|v| *v == format!("{class} rw")),
            "DeviceAllow={class} rw is missing (found {allowed:?})"
        );
    }
    let groups = one("SupplementaryGroups");
    for g in ["video", "gpio"] {
        assert!(
            groups.split_whitespace().any(|x| x == g),
            "SupplementaryGroups lacks {g}"
        );
    }
    // MQTT over IPv4/IPv6, the notify socket, udev's monitor.
    let families = one("RestrictAddressFamilies");
    for f in ["AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"] {
        assert!(
            families.split_whitespace().any(|x| x == f),
            "RestrictAddressFamilies lacks {f}"
        );
    }
    assert!(values(&text, "SystemCallFilter").contains(&"@system-service"));
    for key in [
        "ProtectSystem",
        "ProtectHome",
        "NoNewPrivileges",
        "PrivateTmp",
    ] {
        let v = one(key);
        assert!(v == "yes" || v == "strict", "{key}={v}");
    }
}

#[test]
fn debian_package_installs_what_the_unit_and_config_name() {
    let manifest: toml::Value = toml::from_str(&read("Cargo.toml")).expect("Cargo.toml");
    let deb = manifest
        .get("package")
        .and_then(|p| p.get("metadata"))
        .and_then(|m| m.get("deb"))
        .expect("Cargo.toml has [package.metadata.deb]");
    let assets: Vec<(String, String)> = deb
        .get("assets")
        .and_then(|a| a.as_array())
        .expect("assets")
        .iter()
        .map(|a| {
            let a = a
                .as_array()
                .expect("an asset is [source, destination, mode]");
            (
                a[0].as_str().unwrap().to_string(),
                a[1].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let dest_of = |src: &str| -> String {
        assets
            .iter()
            .find(|(s, _)| s == src)
            .map(|(_, d)| d.clone())
            .unwrap_or_else(|| panic!("the package has no asset {src}"))
    };
    assert_eq!(dest_of("target/release/cellwatch"), "usr/bin/");
    assert_eq!(
        dest_of("packaging/cellwatch.toml"),
        "etc/cellwatch/cellwatch.toml"
    );
    assert!(dest_of("packaging/60-cellwatch.rules").starts_with("usr/lib/udev/rules.d/"));
    assert_eq!(
        dest_of("packaging/cellwatch.sysusers"),
        "usr/lib/sysusers.d/cellwatch.conf"
    );
    for (src, _) in assets.iter().filter(|(s, _)| !s.starts_with("target/")) {
        if src.contains('*') {
            let dir = repo_file(src.trim_end_matches("/*"));
            assert!(dir.is_dir(), "asset folder {src} is missing");
        } else {
            assert!(repo_file(src).is_file(), "asset {src} is missing");
        }
    }
    let conf_files: Vec<&str> = deb
        .get("conf-files")
        .and_then(|c| c.as_array())
        .expect("conf-files")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert_eq!(conf_files, ["/etc/cellwatch/cellwatch.toml"]);
    let units = deb.get("systemd-units").expect("systemd-units");
    assert_eq!(
        units.get("unit-scripts").and_then(|v| v.as_str()),
        Some("systemd/")
    );
    assert!(repo_file("systemd/cellwatch.service").is_file());
    // The rule gives the GPIO nodes to the group the unit names, and the package creates it.
    let rules = read("packaging/60-cellwatch.rules");
    assert!(rules.lines().any(|l| !l.starts_with('#')
        && l.contains("SUBSYSTEM==\"gpio\"")
        && l.contains("GROUP=\"gpio\"")));
    assert!(read("packaging/cellwatch.sysusers")
        .lines()
        .any(|l| l.split_whitespace().collect::<Vec<_>>() == ["g", "gpio", "-", "-"]));
    let postinst = read("packaging/debian/postinst");
    assert!(postinst.contains("#DEBHELPER#") && postinst.contains("systemd-sysusers"));
}

#[test]
fn board_profiles_are_valid_toml_with_a_camera_source() {
    for (profile, source) in [
        ("board/raspberrypi5/cellwatch.toml", "libcamera:0"),
        ("board/raspberrypi4/cellwatch.toml", "libcamera:0"),
        ("board/generic-aarch64/cellwatch.toml", "v4l2:/dev/video0"),
    ] {
        let v: toml::Value =
            toml::from_str(&read(profile)).unwrap_or_else(|e| panic!("{profile}: {e}"));
        let camera = v
            .get("camera")
            .unwrap_or_else(|| panic!("{profile}: no [camera]"));
        assert_eq!(
            camera.get("source").and_then(|s| s.as_str()),
            Some(source),
            "{profile}"
        );
        let fps = camera.get("fps").and_then(|f| f.as_float()).expect("fps");
        assert!(fps > 0.0 && fps <= 30.0, "{profile}: fps {fps}");
    }
    for pi in ["raspberrypi5", "raspberrypi4"] {
        let v: toml::Value = toml::from_str(&read(&format!("board/{pi}/cellwatch.toml"))).unwrap();
        for table in ["button", "led"] {
            let line = v
                .get(table)
                .and_then(|t| t.get("line"))
                .and_then(|l| l.as_str());
            assert!(
                line.is_some_and(|l| l.starts_with("GPIO")),
                "board/{pi}: [{table}] line"
            );
        }
        let config_txt = read(&format!("board/{pi}/config.txt"));
        assert!(config_txt
            .lines()
            .any(|l| l.trim() == "camera_auto_detect=1"));
    }
}

#[test]
fn board_profiles_pass_the_run_configs_own_checks() {
    // Each profile's tables in a whole run config (the demo cell's rigs and components), with
    // an intrinsics file where the profile names one: what a user gets by following the
    // profile's first comment.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for profile in ["raspberrypi5", "raspberrypi4", "generic-aarch64"] {
        let dir = scratch_dir(&format!("board_profile_{profile}"));
        cellwatch::store::camera_file::write(
            &dir.join("camera.yaml"),
            &cellwatch::sim::virtual_cell::default_camera_model(1280, 720),
        )
        .unwrap();
        let text = format!(
            "device_id = \"box\"\nstate_dir = \"state\"\nrigs = \"{}\"\n{}\n\
             [world]\nboard = \"world\"\n[[component]]\nname = \"pallet\"\nboard = \"pallet\"\n",
            root.join("demo/rigs.toml").display(),
            read(&format!("board/{profile}/cellwatch.toml")),
        );
        let parsed =
            cellwatch::config::run::RunConfig::from_toml_str(&text, &dir.join("cellwatch.toml"));
        // The Raspberry Pi profiles' camera is libcamera's: a build without the feature says
        // how to get one (and takes the rest of the profile once the camera is another).
        let parsed = match parsed {
            Err(e) if !cfg!(feature = "libcamera") && profile.starts_with("raspberrypi") => {
                let e = e.to_string();
                assert!(e.contains("--features libcamera"), "board/{profile}: {e}");
                cellwatch::config::run::RunConfig::from_toml_str(
                    &text.replace("source = \"libcamera:0\"", "source = \"v4l2:/dev/video0\""),
                    &dir.join("cellwatch.toml"),
                )
            }
            other => other,
        };
        let config = parsed.unwrap_or_else(|e| panic!("board/{profile}: {e}"));
        if profile.starts_with("raspberrypi") {
            let button = config
                .button
                .as_ref()
                .unwrap_or_else(|| panic!("{profile}: no button"));
            assert!(
                format!("{:?}", button.line).contains("GPIO17"),
                "{profile}: {button:?}"
            );
            assert!(config.led.is_some(), "{profile}: no LED");
        }
    }
}
