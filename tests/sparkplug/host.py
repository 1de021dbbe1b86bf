#!/usr/bin/env python3
"""Independent Sparkplug B 3.0 host application for cellwatch's integration tests.

It subscribes to one Sparkplug group, decodes every payload with pysparkplug
(its protobuf classes, ``Metric.from_pb`` and ``DataType`` decoders, plus the
high-level ``<MessageType>.payload.decode`` as a cross-check), checks a set of
Sparkplug B 3.0 rules per edge node, and writes one JSON line per message to a
transcript. It is deliberately written without looking at cellwatch's edge node.

Usage (with the venv made by tests/sparkplug/setup-venv.sh):

    target/sparkplug-venv/bin/python tests/sparkplug/host.py \
        --host 127.0.0.1 --port 1883 --group G --edge E --out transcript.jsonl \
        [--primary-host-id ID]

stdout: one line ``ready`` once connected and subscribed (and, as primary host,
once the STATE online message has been acknowledged). stderr: messages of note.

stdin, one command a line: ``rebirth`` (NCMD Node Control/Rebirth=true),
``offline`` / ``online`` (STATE, primary host only), ``mark TEXT`` (a marker line
in the transcript), ``quit``. End of stdin counts as ``quit`` unless
``--stdin-eof ignore``. SIGTERM and SIGINT also quit cleanly.

Transcript (truncated at start; JSON objects, one a line, flushed after each):
  message lines: keys recv_ms, dir ("in" received / "out" published by this host),
      topic, type, edge, device, seq, timestamp, qos, retain, bdseq, metrics,
      errors, notes (+ "stale" on NDEATH, "online" and "host_id" on STATE).
      A metric: name (resolved through the births' aliases), alias, datatype
      (Sparkplug spec name: "Double", "UInt64", ...), datatype_id, value,
      is_historical, is_transient, is_null, timestamp, name_sent (was the name
      on the wire); raw_value when the value could not be decoded.
      Values: bytes -> base64, DateTime -> epoch ms, arrays -> lists,
      NaN/inf -> "NaN"/"inf"/"-inf", Float is the float32 widened to a double.
  event lines:   {"recv_ms", "event": "connected"|"disconnected"|"mark", ...}
  last line:     {"summary": {...}}
errors are rule violations, each "<rule>: <detail>" with rule one of
birth-before-data, seq, bdseq, rebirth-metric, alias, timestamp, birth-metric,
datatype, retain, decode, publish. notes are observations that are not
violations (stale NDEATH, bdSeq datatype, QoS, checks made unverifiable
because this host reconnected and may have missed messages, ...).
"""

from __future__ import annotations

import argparse
import base64
import datetime
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any, Optional

try:
    from paho.mqtt import client as paho_mqtt

    import pysparkplug
    from pysparkplug import DataType, Metric, MessageType, NCmd, Topic
    from pysparkplug import _protobuf as spb_pb
except ImportError as exc:  # pragma: no cover - environment problem
    sys.stderr.write(
        f"sparkplug-host: cannot import pysparkplug/paho ({exc}); "
        "run tests/sparkplug/setup-venv.sh and use the venv's python\n"
    )
    sys.exit(3)

REBIRTH = "Node Control/Rebirth"
BDSEQ = "bdSeq"

# Sparkplug B spec names of pysparkplug's DataType members (pysparkplug itself
# names them DOUBLE, UINT64, ... ; the numeric ids are the spec's).
SPEC_NAMES = {
    DataType.UNKNOWN: "Unknown",
    DataType.INT8: "Int8",
    DataType.INT16: "Int16",
    DataType.INT32: "Int32",
    DataType.INT64: "Int64",
    DataType.UINT8: "UInt8",
    DataType.UINT16: "UInt16",
    DataType.UINT32: "UInt32",
    DataType.UINT64: "UInt64",
    DataType.FLOAT: "Float",
    DataType.DOUBLE: "Double",
    DataType.BOOLEAN: "Boolean",
    DataType.STRING: "String",
    DataType.DATETIME: "DateTime",
    DataType.TEXT: "Text",
    DataType.UUID: "UUID",
    DataType.DATASET: "DataSet",
    DataType.BYTES: "Bytes",
    DataType.FILE: "File",
    DataType.TEMPLATE: "Template",
    DataType.PROPERTYSET: "PropertySet",
    DataType.PROPERTYSETLIST: "PropertySetList",
    DataType.INT8_ARRAY: "Int8Array",
    DataType.INT16_ARRAY: "Int16Array",
    DataType.INT32_ARRAY: "Int32Array",
    DataType.INT64_ARRAY: "Int64Array",
    DataType.UINT8_ARRAY: "UInt8Array",
    DataType.UINT16_ARRAY: "UInt16Array",
    DataType.UINT32_ARRAY: "UInt32Array",
    DataType.UINT64_ARRAY: "UInt64Array",
    DataType.FLOAT_ARRAY: "FloatArray",
    DataType.DOUBLE_ARRAY: "DoubleArray",
    DataType.BOOLEAN_ARRAY: "BooleanArray",
    DataType.STRING_ARRAY: "StringArray",
    DataType.DATETIME_ARRAY: "DateTimeArray",
}

INTEGER_TYPES = {
    DataType.INT8, DataType.INT16, DataType.INT32, DataType.INT64,
    DataType.UINT8, DataType.UINT16, DataType.UINT32, DataType.UINT64,
}

EDGE_TYPES = ("NBIRTH", "NDEATH", "NDATA", "DBIRTH", "DDATA", "DDEATH")
SEQ_TYPES = ("NBIRTH", "NDATA", "DBIRTH", "DDATA", "DDEATH")  # carry seq, advance it
CMD_TYPES = ("NCMD", "DCMD")


def now_ms() -> int:
    return int(time.time() * 1000)


def log(msg: str) -> None:
    sys.stderr.write(f"sparkplug-host: {msg}\n")
    sys.stderr.flush()


def dtype_name(dt: Any) -> str:
    try:
        return SPEC_NAMES[DataType(dt)]
    except ValueError:
        return f"Unknown({int(dt)})"


def dtype_of(raw: int) -> Optional[DataType]:
    try:
        return DataType(raw)
    except ValueError:
        return None


def jsonable(value: Any) -> Any:
    """Make a pysparkplug metric value strict-JSON: bytes -> base64, datetime ->
    epoch ms, tuple -> list, NaN/inf -> "NaN"/"inf"/"-inf"."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, (bytes, bytearray)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, datetime.datetime):
        return round(value.timestamp() * 1000)
    if isinstance(value, (tuple, list)):
        return [jsonable(v) for v in value]
    return repr(value)


def raw_oneof(pbm: Any) -> Any:
    field = pbm.WhichOneof("value")
    return None if field is None else jsonable(getattr(pbm, field))


class Scope:
    """Birth-like object handed to pysparkplug's high-level decode: it only needs
    get_name(alias) and get_dtype(name)."""

    def __init__(self, names: dict[int, str], dtypes: dict[str, DataType]):
        self._names = names
        self._dtypes = dtypes

    def get_name(self, alias: int) -> str:
        return self._names[alias]

    def get_dtype(self, name: str) -> DataType:
        return self._dtypes[name]


class EdgeState:
    """What the host knows about one edge node."""

    def __init__(self, gap: bool):
        self.online = False          # an NBIRTH session is current
        self.bdseq: Optional[int] = None
        self.last_birth_bdseq: Optional[int] = None  # survives session ends
        self.last_seq: Optional[int] = None
        # alias -> (name, DataType, device or None); unique across the edge node
        self.aliases: dict[int, tuple[str, DataType, Optional[str]]] = {}
        self.node_dtypes: dict[str, DataType] = {}
        self.devices: dict[str, dict[str, DataType]] = {}  # born devices -> name->dtype
        # The host (re)connected and may have missed messages: history-based
        # checks are notes, not errors, until the next NBIRTH.
        self.gap = gap
        self.seq_unsynced = gap

    def reset_session(self) -> None:
        self.online = False
        self.bdseq = None
        self.last_seq = None
        self.aliases.clear()
        self.node_dtypes.clear()
        self.devices.clear()

    def drop_device(self, device: str) -> None:
        self.devices.pop(device, None)
        for alias in [a for a, (_, _, d) in self.aliases.items() if d == device]:
            del self.aliases[alias]

    def scope(self, device: Optional[str]) -> Scope:
        names = {a: n for a, (n, _, d) in self.aliases.items() if d == device}
        dtypes = self.node_dtypes if device is None else self.devices.get(device, {})
        return Scope(names, dtypes)


class Host:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.group = args.group
        self.edge = args.edge
        self.primary = args.primary_host_id
        # pysparkplug's Topic validates the ids (no '/', '+', '#')
        Topic(group_id=self.group, message_type=MessageType.NCMD, edge_node_id=self.edge)
        self.group_filter = f"spBv1.0/{self.group}/#"
        self.state_topic = (
            str(Topic(message_type=MessageType.STATE, sparkplug_host_id=self.primary))
            if self.primary else None
        )
        self.lock = threading.RLock()
        self.out = open(args.out, "w", encoding="utf-8")
        self.edges: dict[str, EdgeState] = {}
        self.connects = 0
        self.connected = False
        self.ready = threading.Event()
        self.quit = threading.Event()
        self.want_online = True
        self.state_ts = now_ms()     # timestamp shared by the will and the next online STATE
        self.sub_mid: Optional[int] = None
        self.state_mid: Optional[int] = None
        self.sent_payloads: set[bytes] = set()
        # summary counters
        self.counts: dict[str, int] = {}
        self.sent: dict[str, int] = {}
        self.errors_total = 0
        self.errors_by_rule: dict[str, int] = {}
        self.births = {"NBIRTH": 0, "DBIRTH": 0}
        self.last_bdseq: Optional[int] = None
        self.last_ndeath_bdseq: Optional[int] = None
        self.other_edges: set[str] = set()

        self.client = paho_mqtt.Client(
            client_id=f"sparkplug-host-{os.getpid()}",
            clean_session=True,
            protocol=paho_mqtt.MQTTv311,
        )
        self.client.reconnect_delay_set(min_delay=0.2, max_delay=1)
        self.client.on_connect = self.on_connect
        self.client.on_disconnect = self.on_disconnect
        self.client.on_subscribe = self.on_subscribe
        self.client.on_publish = self.on_publish
        self.client.on_message = self.on_message
        if self.primary:
            self.set_will()

    # ------------------------------------------------------------------ output

    def write(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, allow_nan=False, ensure_ascii=False)
        with self.lock:
            self.out.write(line + "\n")
            self.out.flush()

    def event(self, name: str, **fields: Any) -> None:
        self.write({"recv_ms": now_ms(), "event": name, **fields})

    # -------------------------------------------------------------- STATE / will

    def state_payload(self, online: bool, ts: int) -> bytes:
        # pysparkplug's State.encode gives {"timestamp":..,"online":..} (UTF-8 JSON)
        return pysparkplug.State(timestamp=ts, online=online).encode()

    def set_will(self) -> None:
        self.state_ts = now_ms()
        self.client.will_set(
            self.state_topic, self.state_payload(False, self.state_ts), qos=1, retain=True
        )

    def publish_state(self, online: bool, ts: Optional[int] = None) -> Any:
        ts = now_ms() if ts is None else ts
        payload = self.state_payload(online, ts)
        info = self.client.publish(self.state_topic, payload, qos=1, retain=True)
        rec = self.base_record("out", self.state_topic, "STATE")
        rec.update(timestamp=ts, qos=1, retain=True, online=online, host_id=self.primary)
        if info.rc != paho_mqtt.MQTT_ERR_SUCCESS:
            rec["notes"].append(f"publish rc {info.rc} ({paho_mqtt.error_string(info.rc)}); queued")
        with self.lock:
            self.sent["STATE"] = self.sent.get("STATE", 0) + 1
        self.write(rec)
        log(f"published STATE online={str(online).lower()} timestamp={ts}")
        return info

    # ---------------------------------------------------------- paho callbacks

    def on_connect(self, client, userdata, flags, rc) -> None:
        if rc != 0:
            log(f"connection refused: {paho_mqtt.connack_string(rc)}")
            return
        self.connects += 1
        self.connected = True
        reconnect = self.connects > 1
        if reconnect:
            for st in self.edges.values():
                st.gap = True
                st.seq_unsynced = True
            log("reconnected to broker")
        self.event("connected", count=self.connects, session_present=bool(flags.get("session present")))
        subs = [(self.group_filter, 1)]
        if self.state_topic:
            subs.append((self.state_topic, 1))
        rc_sub, self.sub_mid = client.subscribe(subs)
        if rc_sub != paho_mqtt.MQTT_ERR_SUCCESS:
            log(f"subscribe failed rc={rc_sub}")

    def on_disconnect(self, client, userdata, rc) -> None:
        self.connected = False
        if self.quit.is_set():
            return
        log(f"disconnected from broker (rc={rc}); reconnecting")
        self.event("disconnected", rc=rc)
        if self.primary:
            self.set_will()  # fresh timestamp for the next CONNECT's will + online

    def on_subscribe(self, client, userdata, mid, granted_qos) -> None:
        if mid != self.sub_mid:
            return
        if any(q == 0x80 for q in granted_qos):
            log(f"subscription refused by broker: {granted_qos}")
        if self.primary:
            # subscribe first, then publish the birth STATE (3.0 order), with the
            # will's timestamp; after `offline` it republishes offline instead.
            if self.want_online:
                self.state_mid = self.publish_state(True, self.state_ts).mid
            else:
                self.state_mid = self.publish_state(False).mid
        else:
            self.ready.set()

    def on_publish(self, client, userdata, mid) -> None:
        if self.state_mid is not None and mid == self.state_mid:
            self.ready.set()

    def on_message(self, client, userdata, msg) -> None:
        try:
            self.handle(msg.topic, bytes(msg.payload), msg.qos, bool(msg.retain))
        except Exception as exc:  # never let a payload kill paho's thread
            traceback.print_exc(file=sys.stderr)
            rec = self.base_record("in", msg.topic, None)
            rec["errors"].append(f"decode: internal error: {type(exc).__name__}: {exc}")
            self.count_errors(rec["errors"])
            self.write(rec)

    # -------------------------------------------------------------- decoding

    def base_record(self, direction: str, topic: str, mtype: Optional[str]) -> dict[str, Any]:
        return {
            "recv_ms": now_ms(), "dir": direction, "topic": topic, "type": mtype,
            "edge": None, "device": None, "seq": None, "timestamp": None,
            "qos": None, "retain": None, "bdseq": None,
            "metrics": [], "errors": [], "notes": [],
        }

    def count_errors(self, errors: list[str]) -> None:
        with self.lock:
            self.errors_total += len(errors)
            for e in errors:
                rule = e.split(":", 1)[0]
                self.errors_by_rule[rule] = self.errors_by_rule.get(rule, 0) + 1

    def handle(self, topic_str: str, raw: bytes, qos: int, retain: bool) -> None:
        parts = topic_str.split("/")
        mtype = parts[2] if len(parts) > 2 else None
        if len(parts) > 1 and parts[1] == "STATE":
            mtype = "STATE"
        rec = self.base_record("in", topic_str, mtype)
        rec.update(qos=qos, retain=retain)
        errors: list[str] = rec["errors"]
        notes: list[str] = rec["notes"]
        with self.lock:
            self.counts[mtype or "?"] = self.counts.get(mtype or "?", 0) + 1

        try:
            topic = Topic.from_str(topic_str)
        except Exception as exc:
            errors.append(f"decode: bad topic: {exc}")
            self.count_errors(errors)
            self.write(rec)
            return

        if topic.message_type == MessageType.STATE:
            self.handle_state(topic, raw, rec)
            return

        rec["edge"] = topic.edge_node_id
        rec["device"] = topic.device_id
        if len(parts) > 5:
            notes.append(f"topic has {len(parts) - 5} extra level(s)")
        if topic.edge_node_id is None or mtype not in EDGE_TYPES + CMD_TYPES:
            errors.append("decode: not a Sparkplug edge-node topic")
            self.count_errors(errors)
            self.write(rec)
            return
        device_type = mtype.startswith("D")
        if device_type and topic.device_id is None:
            errors.append(f"decode: {mtype} topic without a device id")
        if not device_type and topic.device_id is not None:
            errors.append(f"decode: {mtype} topic with a device id")
            rec["device"] = None

        try:
            pb = spb_pb.Payload.FromString(raw)
        except Exception as exc:
            errors.append(f"decode: protobuf: {type(exc).__name__}: {exc}")
            self.count_errors(errors)
            self.write(rec)
            log(f"undecodable payload on {topic_str} ({len(raw)} bytes)")
            return
        rec["seq"] = pb.seq if pb.HasField("seq") else None
        rec["timestamp"] = pb.timestamp if pb.HasField("timestamp") else None

        if topic.edge_node_id != self.edge:
            self.other_edges.add(topic.edge_node_id)
        st = self.edges.get(topic.edge_node_id)
        if st is None:
            st = self.edges[topic.edge_node_id] = EdgeState(gap=self.connects > 1)

        if mtype in CMD_TYPES:
            rec["metrics"] = [self.metric_record(m, errors, notes) for m in pb.metrics]
            if raw in self.sent_payloads:
                notes.append(f"echo of this host's own {mtype}")
            self.cross_check(mtype, raw, None, notes)
            self.count_errors(errors)
            self.write(rec)
            return

        device = rec["device"]
        check = self.checker(st, errors, notes)

        # ---- rules common to the seq-carrying messages
        if retain:
            errors.append(f"retain: {mtype} was published retained (must be retain=false)")
        if mtype in ("NBIRTH", "DBIRTH", "NDATA", "DDATA"):
            if rec["timestamp"] is None:
                errors.append(f"timestamp: {mtype} payload has no timestamp")
            if qos != 0:
                notes.append(f"{mtype} arrived at QoS {qos} (3.0: publish at QoS 0)")
        if mtype in SEQ_TYPES:
            self.check_seq(st, mtype, rec["seq"], errors, notes)

        if mtype == "NBIRTH":
            self.handle_nbirth(st, pb, rec, raw, errors, notes)
        elif mtype == "DBIRTH":
            if not st.online:
                check("birth-before-data", "DBIRTH before any NBIRTH of the current session")
            self.handle_dbirth(st, device, pb, rec, raw, errors, notes)
        elif mtype in ("NDATA", "DDATA"):
            if not st.online:
                check("birth-before-data", f"{mtype} before any NBIRTH of the current session")
            elif mtype == "DDATA" and device not in st.devices:
                check("birth-before-data", f"DDATA for device {device!r} with no DBIRTH since the last NBIRTH")
            scope_dev = device if mtype == "DDATA" else None
            rec["metrics"] = [
                self.data_metric(st, scope_dev, m, errors, notes) for m in pb.metrics
            ]
            self.cross_check(mtype, raw, st.scope(scope_dev), notes)
        elif mtype == "DDEATH":
            if not st.online:
                check("birth-before-data", "DDEATH before any NBIRTH of the current session")
            elif device not in st.devices:
                check("birth-before-data", f"DDEATH for device {device!r} with no DBIRTH since the last NBIRTH")
            rec["metrics"] = [self.metric_record(m, errors, notes) for m in pb.metrics]
            if device is not None:
                st.drop_device(device)
            self.cross_check(mtype, raw, None, notes)
        elif mtype == "NDEATH":
            self.handle_ndeath(st, pb, rec, raw, errors, notes)

        if mtype in ("NBIRTH", "NDEATH") and topic.edge_node_id == self.edge:
            log(f"{mtype} bdSeq={rec['bdseq']} {'; '.join(errors + notes)}".rstrip())
        self.count_errors(errors)
        self.write(rec)

    def checker(self, st: EdgeState, errors: list[str], notes: list[str]):
        def check(rule: str, text: str) -> None:
            if st.gap:
                notes.append(f"{rule}: {text} (unverifiable: host reconnected since the last NBIRTH)")
            else:
                errors.append(f"{rule}: {text}")
        return check

    def check_seq(self, st: EdgeState, mtype: str, seq: Optional[int], errors, notes) -> None:
        if seq is None:
            errors.append(f"seq: {mtype} has no seq")
            return
        if seq > 255:
            errors.append(f"seq: {mtype} seq {seq} is outside 0..255")
        if mtype == "NBIRTH":
            if seq != 0:
                errors.append(f"seq: NBIRTH seq is {seq}, must be 0")
            return  # handle_nbirth sets last_seq
        if st.online and st.last_seq is not None:
            expected = (st.last_seq + 1) % 256
            if seq != expected:
                text = f"{mtype} seq {seq}, expected {expected} (previous {st.last_seq})"
                if st.seq_unsynced:
                    notes.append(f"seq: {text} (unverifiable: host reconnected)")
                else:
                    errors.append(f"seq: {text}")
        st.last_seq = seq
        st.seq_unsynced = False

    # ---------------------------------------------------------- metrics

    def metric_record(self, pbm: Any, errors: list[str], notes: list[str],
                      name_sent: Optional[bool] = None) -> dict[str, Any]:
        """Decode one (possibly name/datatype-resolved) protobuf metric with
        pysparkplug's Metric.from_pb."""
        if name_sent is None:
            name_sent = pbm.HasField("name")
        dt = dtype_of(pbm.datatype)
        rec = {
            "name": pbm.name if pbm.HasField("name") else None,
            "alias": pbm.alias if pbm.HasField("alias") else None,
            "datatype": dtype_name(pbm.datatype),
            "datatype_id": pbm.datatype,
            "value": None,
            "is_historical": pbm.is_historical,
            "is_transient": pbm.is_transient,
            "is_null": pbm.is_null,
            "timestamp": pbm.timestamp if pbm.HasField("timestamp") else None,
            "name_sent": name_sent,
        }
        label = rec["name"] if rec["name"] is not None else f"alias {rec['alias']}"
        if dt is None:
            errors.append(f"decode: metric {label}: datatype {pbm.datatype} is not a Sparkplug datatype")
            rec["raw_value"] = raw_oneof(pbm)
            return rec
        if dt == DataType.UNKNOWN and pbm.WhichOneof("value") is not None:
            # unresolvable datatype (alias error already reported): keep the raw value
            rec["raw_value"] = raw_oneof(pbm)
            return rec
        try:
            m = Metric.from_pb(pbm)
        except Exception as exc:
            errors.append(f"decode: metric {label} ({rec['datatype']}): {type(exc).__name__}: {exc}")
            rec["raw_value"] = raw_oneof(pbm)
            return rec
        if dt == DataType.DATETIME and pbm.WhichOneof("value") == "long_value":
            rec["value"] = pbm.long_value  # the wire's epoch ms, not a rounded float
        else:
            rec["value"] = jsonable(m.value)
        rec["name"] = m.name
        rec["alias"] = m.alias
        rec["is_historical"] = m.is_historical
        rec["is_transient"] = m.is_transient
        rec["is_null"] = m.is_null
        rec["timestamp"] = m.timestamp
        if m.is_null and m.value is not None:
            notes.append(f"metric {label}: is_null set but a value is present")
        return rec

    def birth_metrics(self, st: EdgeState, device: Optional[str], pb: Any, mtype: str,
                      errors: list[str], notes: list[str]) -> list[dict[str, Any]]:
        out = []
        dtypes: dict[str, DataType] = {}
        for pbm in pb.metrics:
            name = pbm.name if pbm.HasField("name") else None
            dt = dtype_of(pbm.datatype)
            if name is None:
                errors.append(f"birth-metric: {mtype} metric (alias {pbm.alias if pbm.HasField('alias') else None}) has no name")
            if dt is None or dt == DataType.UNKNOWN:
                errors.append(f"birth-metric: {mtype} metric {name!r} has no valid datatype ({pbm.datatype})")
            if not pbm.HasField("timestamp"):
                notes.append(f"metric {name!r} has no timestamp (3.0: every birth/data metric carries one)")
            if name is not None and dt is not None:
                if name in dtypes:
                    errors.append(f"birth-metric: {mtype} lists metric {name!r} twice")
                dtypes[name] = dt
            if pbm.HasField("alias") and name is not None:
                alias = pbm.alias
                prev = st.aliases.get(alias)
                if prev is not None and (prev[0], prev[2]) != (name, device):
                    where = f"device {prev[2]!r}" if prev[2] else "the NBIRTH"
                    errors.append(
                        f"alias: {mtype} alias {alias} for {name!r} already used by {prev[0]!r} in {where}"
                    )
                else:
                    st.aliases[alias] = (name, dt or DataType.UNKNOWN, device)
            out.append(self.metric_record(pbm, errors, notes))
        if device is None:
            st.node_dtypes.update(dtypes)
        else:
            st.devices[device] = dtypes
        return out

    def data_metric(self, st: EdgeState, device: Optional[str], pbm: Any,
                    errors: list[str], notes: list[str]) -> dict[str, Any]:
        """Resolve name/datatype from the births as pysparkplug's own decode
        does (metric.name = birth.get_name(alias), datatype = birth.get_dtype),
        but against the whole edge node's aliases, then decode it."""
        name_sent = pbm.HasField("name")
        scope_dtypes = st.node_dtypes if device is None else st.devices.get(device, {})
        where = "NBIRTH" if device is None else f"DBIRTH of {device!r}"
        if pbm.HasField("alias"):
            entry = st.aliases.get(pbm.alias)
            if entry is None:
                text = f"alias: unknown alias {pbm.alias}" + (f" (name {pbm.name!r})" if name_sent else "")
                born = st.online and (device is None or device in st.devices)
                if born:
                    errors.append(text)
                else:  # birth-before-data already says why
                    notes.append(f"{text} (no birth to resolve it)")
            else:
                bname, bdt, bdev = entry
                if bdev != device:
                    errors.append(
                        f"alias: alias {pbm.alias} ({bname!r}) belongs to "
                        f"{'device ' + repr(bdev) if bdev else 'the node'}, not the {where}"
                    )
                if name_sent and pbm.name != bname:
                    errors.append(f"alias: alias {pbm.alias} is {bname!r} in the birth but named {pbm.name!r}")
                if not name_sent:
                    pbm.name = bname
                if pbm.datatype == DataType.UNKNOWN:
                    pbm.datatype = bdt
        elif not name_sent:
            errors.append("alias: data metric has neither name nor alias")
        elif st.online and pbm.name not in scope_dtypes:
            notes.append(f"metric {pbm.name!r} is not in the {where}")
        if name_sent and pbm.HasField("alias"):
            notes.append(f"metric {pbm.name!r} sends both name and alias (3.0: alias only)")
        if pbm.HasField("name"):
            bdt = scope_dtypes.get(pbm.name)
            if bdt is not None:
                if pbm.datatype == DataType.UNKNOWN:
                    pbm.datatype = bdt
                elif pbm.datatype != bdt:
                    errors.append(
                        f"datatype: {pbm.name!r} is {dtype_name(pbm.datatype)} here but {dtype_name(bdt)} in the birth"
                    )
        if not pbm.HasField("timestamp"):
            notes.append(f"metric {pbm.name if pbm.HasField('name') else pbm.alias!r} has no timestamp")
        return self.metric_record(pbm, errors, notes, name_sent=name_sent)

    def cross_check(self, mtype: str, raw: bytes, scope: Optional[Scope], notes: list[str]) -> None:
        """Decode once more with pysparkplug's high-level payload class, as a
        stock pysparkplug host would; a failure is a note (the rules above are
        what count)."""
        try:
            MessageType(mtype).payload.decode(raw, birth=scope)
        except Exception as exc:
            notes.append(f"pysparkplug {MessageType(mtype).payload.__name__}.decode failed: {type(exc).__name__}: {exc}")

    # ---------------------------------------------------------- births/deaths

    def handle_nbirth(self, st: EdgeState, pb: Any, rec, raw, errors, notes) -> None:
        was_online, old_bdseq = st.online, st.bdseq
        st.reset_session()
        st.gap = False
        st.seq_unsynced = False
        rec["metrics"] = self.birth_metrics(st, None, pb, "NBIRTH", errors, notes)
        byname = {m["name"]: m for m in rec["metrics"] if m["name"] is not None}
        bd = byname.get(BDSEQ)
        if bd is None:
            errors.append("bdseq: NBIRTH has no bdSeq metric")
        else:
            rec["bdseq"] = bd["value"] if isinstance(bd["value"], int) else None
            if bd["datatype"] != "UInt64":
                notes.append(f"bdSeq datatype is {bd['datatype']} (3.0 spec: UInt64)")
            if rec["bdseq"] is None:
                errors.append(f"bdseq: NBIRTH bdSeq has no integer value ({bd['value']!r})")
        rb = byname.get(REBIRTH)
        if rb is None:
            errors.append(f"rebirth-metric: NBIRTH has no {REBIRTH!r} metric")
        else:
            if rb["datatype"] != "Boolean":
                errors.append(f"rebirth-metric: {REBIRTH!r} is {rb['datatype']}, must be Boolean")
            elif rb["value"] is not False:
                errors.append(f"rebirth-metric: {REBIRTH!r} is {rb['value']!r} in the NBIRTH, must be false")
        new = rec["bdseq"]
        if was_online and old_bdseq is not None and new is not None and new != old_bdseq:
            notes.append(f"new session (bdSeq {new}) while bdSeq {old_bdseq} was current: its NDEATH was not seen")
        prev = st.last_birth_bdseq
        if prev is not None and new is not None and new not in (prev, (prev + 1) % 256):
            notes.append(f"bdSeq {new} follows {prev} (expected {prev} on a rebirth or {(prev + 1) % 256} on a new connection)")
        if new is not None:
            st.last_birth_bdseq = new
        st.online = True
        st.bdseq = new
        st.last_seq = rec["seq"]
        with self.lock:
            self.births["NBIRTH"] += 1
            if rec["edge"] == self.edge:
                self.last_bdseq = rec["bdseq"]
        self.cross_check("NBIRTH", raw, None, notes)

    def handle_dbirth(self, st: EdgeState, device: Optional[str], pb: Any, rec, raw, errors, notes) -> None:
        if device is None:
            return
        st.drop_device(device)
        rec["metrics"] = self.birth_metrics(st, device, pb, "DBIRTH", errors, notes)
        with self.lock:
            self.births["DBIRTH"] += 1
        self.cross_check("DBIRTH", raw, None, notes)

    def handle_ndeath(self, st: EdgeState, pb: Any, rec, raw, errors, notes) -> None:
        if rec["seq"] is not None:
            notes.append(f"NDEATH carries seq {rec['seq']} (3.0: NDEATH has no seq)")
        if rec["qos"] == 0:
            notes.append("NDEATH arrived at QoS 0 (3.0: the will is QoS 1)")
        metrics = []
        bd = None
        for pbm in pb.metrics:
            if pbm.HasField("name") and pbm.name == BDSEQ and pbm.datatype == DataType.UNKNOWN:
                pbm.datatype = st.node_dtypes.get(BDSEQ, DataType.UNKNOWN)
            m = self.metric_record(pbm, errors, notes)
            metrics.append(m)
            if m["name"] == BDSEQ:
                bd = m
        rec["metrics"] = metrics
        if len(metrics) > 1:
            notes.append(f"NDEATH has {len(metrics)} metrics (3.0: only bdSeq)")
        rec["stale"] = False
        if bd is None:
            errors.append("bdseq: NDEATH has no bdSeq metric")
        else:
            rec["bdseq"] = bd["value"] if isinstance(bd["value"], int) else None
            if bd["datatype"] != "UInt64":
                notes.append(f"bdSeq datatype is {bd['datatype']} (3.0 spec: UInt64)")
            with self.lock:
                if rec["edge"] == self.edge:
                    self.last_ndeath_bdseq = rec["bdseq"]
            if st.online and st.bdseq is not None and rec["bdseq"] == st.bdseq:
                notes.append(f"session ended: edge node offline (bdSeq {st.bdseq})")
                st.reset_session()
            elif st.online and st.bdseq is None:
                notes.append("session ended: the NBIRTH had no bdSeq to match")
                st.reset_session()
            else:
                rec["stale"] = True
                cur = st.bdseq if st.online else "none (node offline)"
                notes.append(f"stale NDEATH: bdSeq {rec['bdseq']}, current NBIRTH bdSeq {cur}; ignored")
        self.cross_check("NDEATH", raw, None, notes)

    def handle_state(self, topic: Topic, raw: bytes, rec) -> None:
        rec["host_id"] = topic.sparkplug_host_id
        try:
            state = pysparkplug.State.decode(raw)
            rec["online"] = bool(state.online)
            rec["timestamp"] = state.timestamp
        except Exception as exc:
            rec["errors"].append(f"decode: STATE: {type(exc).__name__}: {exc}")
        self.count_errors(rec["errors"])
        self.write(rec)

    # ---------------------------------------------------------- commands

    def rebirth(self, edge: Optional[str] = None) -> None:
        edge = edge or self.edge
        topic = str(Topic(group_id=self.group, message_type=MessageType.NCMD, edge_node_id=edge))
        ts = now_ms()
        payload = NCmd(
            timestamp=ts,
            metrics=(Metric(timestamp=ts, name=REBIRTH, datatype=DataType.BOOLEAN, value=True),),
        ).encode(include_dtypes=True)  # pysparkplug leaves datatypes out by default
        with self.lock:
            self.sent_payloads.add(payload)
            self.sent["NCMD"] = self.sent.get("NCMD", 0) + 1
        info = self.client.publish(topic, payload, qos=0, retain=False)
        rec = self.base_record("out", topic, "NCMD")
        pb = spb_pb.Payload.FromString(payload)
        rec.update(edge=edge, timestamp=pb.timestamp, qos=0, retain=False)
        rec["metrics"] = [self.metric_record(m, rec["errors"], rec["notes"]) for m in pb.metrics]
        if info.rc != paho_mqtt.MQTT_ERR_SUCCESS:
            rec["errors"].append(f"publish: rc {info.rc} ({paho_mqtt.error_string(info.rc)})")
            log(f"NCMD rebirth to {edge} not sent: {paho_mqtt.error_string(info.rc)}")
        else:
            log(f"sent NCMD {REBIRTH}=true to {edge}")
        self.write(rec)

    def command(self, line: str) -> None:
        cmd, _, arg = line.strip().partition(" ")
        arg = arg.strip()
        if not cmd:
            return
        if cmd == "rebirth":
            self.rebirth(arg or None)
        elif cmd in ("offline", "online"):
            if not self.primary:
                log(f"'{cmd}' needs --primary-host-id; ignored")
                return
            self.want_online = cmd == "online"
            if self.want_online:
                # The will of the current connection keeps its (older) timestamp;
                # the next CONNECT's will gets this one (3.0: birth ts == will ts).
                self.set_will()
                self.publish_state(True, self.state_ts)
            else:
                self.publish_state(False)
        elif cmd == "mark":
            self.event("mark", text=arg)
        elif cmd == "quit":
            self.quit.set()
        else:
            log(f"unknown command {line.strip()!r} (rebirth, offline, online, mark TEXT, quit)")

    def stdin_loop(self) -> None:
        try:
            for line in sys.stdin:
                try:
                    self.command(line)
                except Exception:
                    traceback.print_exc(file=sys.stderr)
                if self.quit.is_set():
                    return
        except Exception:
            traceback.print_exc(file=sys.stderr)
        if self.args.stdin_eof == "quit":
            log("stdin closed: quitting")
            self.quit.set()

    # ---------------------------------------------------------- life cycle

    def summary(self) -> dict[str, Any]:
        st = self.edges.get(self.edge)
        with self.lock:
            return {
                "recv_ms": now_ms(),
                "counts": dict(self.counts),
                "sent": dict(self.sent),
                "errors": self.errors_total,
                "errors_by_rule": dict(self.errors_by_rule),
                "births": dict(self.births),
                "births_seen": self.births["NBIRTH"] + self.births["DBIRTH"],
                "last_bdseq": self.last_bdseq,
                "last_ndeath_bdseq": self.last_ndeath_bdseq,
                "node_online": bool(st and st.online),
                "devices_online": sorted(st.devices) if st else [],
                "connects": self.connects,
                "other_edges": sorted(self.other_edges),
            }

    def run(self) -> int:
        self.client.connect_async(self.args.host, self.args.port, keepalive=self.args.keepalive)
        self.client.loop_start()
        if not self.args.no_stdin:
            threading.Thread(target=self.stdin_loop, name="stdin", daemon=True).start()
        deadline = time.monotonic() + self.args.connect_timeout
        while not self.ready.is_set():
            if self.quit.wait(0.05):
                break
            if time.monotonic() > deadline:
                log(f"not connected to {self.args.host}:{self.args.port} within {self.args.connect_timeout}s")
                self.client.loop_stop()
                self.write({"summary": self.summary()})
                return 2
        if self.ready.is_set():
            sys.stdout.write("ready\n")
            sys.stdout.flush()
            log(f"ready: subscribed to {self.group_filter}"
                + (f", primary host {self.primary}" if self.primary else ""))
        while not self.quit.wait(0.2):
            pass
        self.shutdown()
        return 0

    def shutdown(self) -> None:
        if self.primary and self.connected:
            info = self.publish_state(False)
            try:
                info.wait_for_publish(timeout=2)  # the PUBACK, so it is on the broker
            except (RuntimeError, ValueError) as exc:
                log(f"STATE offline not confirmed: {exc}")
        self.client.disconnect()
        self.client.loop_stop()
        self.write({"summary": self.summary()})
        self.out.close()
        log("quit")


def main() -> int:
    ap = argparse.ArgumentParser(description="Sparkplug B 3.0 host application (test harness)")
    ap.add_argument("--host", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--group", required=True)
    ap.add_argument("--edge", required=True)
    ap.add_argument("--out", required=True, help="transcript file (JSON lines; truncated at start)")
    ap.add_argument("--primary-host-id", default=None)
    ap.add_argument("--keepalive", type=int, default=10)
    ap.add_argument("--connect-timeout", type=float, default=30.0,
                    help="exit 2 if not ready within this many seconds")
    ap.add_argument("--stdin-eof", choices=("quit", "ignore"), default="quit")
    ap.add_argument("--no-stdin", action="store_true", help="do not read commands; run until SIGTERM")
    args = ap.parse_args()
    try:
        host = Host(args)
    except ValueError as exc:
        log(f"bad argument: {exc}")
        return 2

    def on_signal(signum, frame):
        host.quit.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return host.run()


if __name__ == "__main__":
    sys.exit(main())
