#!/usr/bin/env python3
"""Checks cellwatch's Home Assistant discovery messages with Home Assistant's own code.

Input: a file of retained discovery messages, one per line, ``topic<TAB>payload`` (as
``mosquitto_sub -F '%t\t%p'`` prints them). Each config is validated by the discovery schema
of its platform in the installed ``homeassistant`` package (sensor, binary_sensor, event:
``DISCOVERY_SCHEMA``; device_automation: ``device_trigger.TRIGGER_DISCOVERY_SCHEMA``; the
``device`` and ``origin`` blocks by the MQTT integration's own schemas), and every template is
rendered with Jinja2 (Home Assistant's template engine) on sample payloads of the box's
topics: a sensor's template must give a number or one of its options, a binary sensor's one
of payload_on/payload_off, an event entity's either nothing (ignored by Home Assistant) or a
JSON object whose event_type is one of its event_types, a trigger's its payload exactly for
the events it is meant for. Prints one line per message and a summary; exit 1 on any failure.
"""

import json
import sys

import jinja2.sandbox
import voluptuous as vol
from homeassistant.components.mqtt import binary_sensor, device_trigger, event, sensor
from homeassistant.components.mqtt import mixins
from homeassistant.const import __version__ as HA_VERSION

SCHEMAS = {
    "sensor": sensor.DISCOVERY_SCHEMA,
    "binary_sensor": binary_sensor.DISCOVERY_SCHEMA,
    "event": event.DISCOVERY_SCHEMA,
    "device_automation": device_trigger.TRIGGER_DISCOVERY_SCHEMA,
}

ENV = jinja2.sandbox.ImmutableSandboxedEnvironment()


def render(template: str, payload: str) -> str:
    try:
        value_json = json.loads(payload)
    except ValueError:
        value_json = None
    return ENV.from_string(template).render(value=payload, value_json=value_json).strip()


def component_state(status: str) -> str:
    return json.dumps({"status": status, "offset_mm": [0.1, 0, 0], "distance_mm": 0.1234,
                       "angle_deg": 0.01, "noise_mm": 0.05, "noise_deg": 0.01,
                       "min_detectable_mm": None, "min_detectable_deg": None,
                       "threshold_mm": 1.5, "threshold_deg": 0.5, "has_reference": True,
                       "ts": "2026-12-24T09:00:00.000Z"})


def an_event(kind: str, component):
    return json.dumps({"id": "cell-a-0badcafe-7", "type": kind, "component": component,
                       "distance_mm": 2.5, "angle_deg": 0.1, "offset_mm": [2.5, 0, 0],
                       "ts": "2026-12-24T09:00:00.000Z"})


EVENT_KINDS = ["moved", "returned", "missing", "found", "reference_established",
               "reference_moved", "camera_moved", "robot_moved", "acknowledged",
               "recalibrated", "recalibration_failed"]


def samples(config: dict, components: list[str]) -> list[str]:
    topic = config.get("state_topic") or config.get("topic", "")
    if topic.endswith("/events"):
        return [an_event(k, c) for k in EVENT_KINDS for c in components + ["robot", None]]
    if topic.endswith("/state") and "/component/" in topic or topic.endswith("/robot/state"):
        return [component_state(s) for s in ("ok", "moved", "missing")]
    if topic.endswith("/state"):
        return [json.dumps({"state": s, "fault": None, "ts": "x"})
                for s in ("starting", "running", "calibrating", "fault")]
    return []


def check(topic: str, raw: str, components: list[str]) -> list[str]:
    platform = topic.split("/")[1]
    problems = []
    config = json.loads(raw)
    try:
        validated = SCHEMAS[platform](dict(config))
    except (vol.Invalid, KeyError) as e:
        return [f"schema: {e}"]
    for block, schema in (("device", mixins.MQTT_ENTITY_DEVICE_INFO_SCHEMA),
                          ("origin", mixins.MQTT_ORIGIN_INFO_SCHEMA)):
        try:
            schema(dict(config[block]))
        except (vol.Invalid, KeyError) as e:
            problems.append(f"{block}: {e}")
    template = config.get("value_template", "")
    for payload in samples(config, components):
        out = render(template, payload)
        if platform == "sensor":
            options = config.get("options")
            ok = out in options if options else _is_number(out)
            if not ok:
                problems.append(f"template gave {out!r} for {payload}")
        elif platform == "binary_sensor":
            if out not in (config.get("payload_on", "ON"), config.get("payload_off", "OFF")):
                problems.append(f"template gave {out!r}")
        elif platform == "event":
            if out == "":
                continue
            try:
                ev = json.loads(out)
            except ValueError as e:
                problems.append(f"template gave no JSON ({e}): {out!r}")
                continue
            if ev.get("event_type") not in config["event_types"]:
                problems.append(f"event_type {ev.get('event_type')!r} not in {config['event_types']}")
        elif platform == "device_automation":
            e = json.loads(payload)
            meant = out == config["payload"]
            subject = e["component"] or "cell"
            want = e["type"] == config["type"] and subject == config["subtype"]
            if meant != want:
                problems.append(f"trigger {config['type']}/{config['subtype']} "
                                f"{'fires' if meant else 'does not fire'} on {e['type']}/{subject}")
    # Keys the schema removed are keys this Home Assistant does not know (origin is taken out
    # by the discovery code before the platform's schema and checked above).
    dropped = sorted(set(config) - set(validated) - {"platform", "origin"})
    if dropped:
        print(f"  note {topic}: not in Home Assistant {HA_VERSION}'s schema: {dropped}")
    return problems


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def main() -> int:
    lines = [l.rstrip("\n") for l in open(sys.argv[1]) if "\t" in l]
    messages = [l.split("\t", 1) for l in lines]
    components = sorted({json.loads(p).get("subtype") for t, p in messages
                         if "/device_automation/" in t} - {"cell", "robot", None})
    failed = 0
    per_platform: dict[str, int] = {}
    for topic, payload in messages:
        problems = check(topic, payload, components)
        platform = topic.split("/")[1]
        per_platform[platform] = per_platform.get(platform, 0) + 1
        print(("FAIL " if problems else "ok   ") + topic)
        for p in problems:
            print("     " + p)
        failed += bool(problems)
    print(f"Home Assistant {HA_VERSION}: {len(messages)} discovery messages "
          f"({', '.join(f'{n} {p}' for p, n in sorted(per_platform.items()))}), {failed} failed")
    return 1 if failed or not messages else 0


if __name__ == "__main__":
    sys.exit(main())
