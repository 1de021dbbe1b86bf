//! The Sparkplug B payload (Eclipse Sparkplug 3.0, chapter "Payloads", `sparkplug_b.proto`,
//! proto2, package `org.eclipse.tahu.protobuf`) as prost messages: only the parts cellwatch
//! sends or reads. Fields cellwatch never uses (templates, data sets, metadata, property sets,
//! extensions) are left out: protobuf skips unknown fields on decoding, so a host's NCMD that
//! carries them still decodes, and leaving them out changes nothing on the wire.
//!
//! Must not touch: topics, session rules (`node`), IO.

/// `Payload`: one Sparkplug message body.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Payload {
    /// When the message was sent, ms since the Unix epoch (UTC).
    #[prost(uint64, optional, tag = "1")]
    pub timestamp: Option<u64>,
    #[prost(message, repeated, tag = "2")]
    pub metrics: Vec<Metric>,
    /// 0..=255, NBIRTH 0, then one more per message of the session; none on NDEATH.
    #[prost(uint64, optional, tag = "3")]
    pub seq: Option<u64>,
    #[prost(string, optional, tag = "4")]
    pub uuid: Option<String>,
    #[prost(bytes = "vec", optional, tag = "5")]
    pub body: Option<Vec<u8>>,
}

/// `Payload.Metric`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Metric {
    /// Sent in births (with the alias) and commands; data messages carry only the alias.
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    #[prost(uint64, optional, tag = "2")]
    pub alias: Option<u64>,
    /// When the value was taken, ms since the Unix epoch.
    #[prost(uint64, optional, tag = "3")]
    pub timestamp: Option<u64>,
    /// A [`DataType`] number; sent in births.
    #[prost(uint32, optional, tag = "4")]
    pub datatype: Option<u32>,
    /// A value from the past (sent after an outage): a host records it, it is not the live one.
    #[prost(bool, optional, tag = "5")]
    pub is_historical: Option<bool>,
    #[prost(bool, optional, tag = "6")]
    pub is_transient: Option<bool>,
    /// The metric has no value now (e.g. no calibration in force).
    #[prost(bool, optional, tag = "7")]
    pub is_null: Option<bool>,
    #[prost(oneof = "MetricValue", tags = "10, 11, 12, 13, 14, 15, 16")]
    pub value: Option<MetricValue>,
}

/// `Payload.Metric.value` (the oneof), the scalar members.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum MetricValue {
    /// Int8, Int16, Int32, UInt8, UInt16, UInt32 (signed ones two's complement in 32 bits).
    #[prost(uint32, tag = "10")]
    Int(u32),
    /// Int64, UInt64, DateTime.
    #[prost(uint64, tag = "11")]
    Long(u64),
    #[prost(float, tag = "12")]
    Float(f32),
    #[prost(double, tag = "13")]
    Double(f64),
    #[prost(bool, tag = "14")]
    Boolean(bool),
    /// String, Text, UUID.
    #[prost(string, tag = "15")]
    String(String),
    #[prost(bytes = "vec", tag = "16")]
    Bytes(Vec<u8>),
}

/// The `DataType` numbers cellwatch uses (the specification's enum).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DataType {
    UInt32 = 7,
    UInt64 = 8,
    Double = 10,
    Boolean = 11,
    String = 12,
}

impl DataType {
    pub fn of(value: &MetricValue) -> DataType {
        match value {
            MetricValue::Int(_) => DataType::UInt32,
            MetricValue::Long(_) => DataType::UInt64,
            MetricValue::Float(_) | MetricValue::Double(_) => DataType::Double,
            MetricValue::Boolean(_) => DataType::Boolean,
            MetricValue::String(_) | MetricValue::Bytes(_) => DataType::String,
        }
    }
}

/// Bytes on the wire.
pub fn encode(payload: &Payload) -> Vec<u8> {
    prost::Message::encode_to_vec(payload)
}

/// A payload from the wire; the error says what protobuf found wrong.
pub fn decode(bytes: &[u8]) -> Result<Payload, String> {
    <Payload as prost::Message>::decode(bytes)
        .map_err(|e| format!("not a Sparkplug B payload: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes worked out by hand from the protobuf encoding rules, so the derive's field
    /// numbers and wire types are checked against the specification's, not against itself.
    #[test]
    fn a_metric_encodes_with_the_specification_field_numbers() {
        let p = Payload {
            timestamp: Some(1),
            metrics: vec![Metric {
                name: Some("bdSeq".into()),
                alias: None,
                timestamp: None,
                datatype: Some(DataType::UInt64 as u32),
                is_historical: None,
                is_transient: None,
                is_null: None,
                value: Some(MetricValue::Long(3)),
            }],
            seq: Some(0),
            uuid: None,
            body: None,
        };
        let bytes = encode(&p);
        let want: Vec<u8> = vec![
            0x08, 0x01, // 1: timestamp varint 1
            0x12, 0x0b, // 2: metrics, 11 bytes
            0x0a, 0x05, b'b', b'd', b'S', b'e', b'q', // 1: name
            0x20, 0x08, // 4: datatype UInt64
            0x58, 0x03, // 11: long_value 3
            0x18, 0x00, // 3: seq 0
        ];
        assert_eq!(bytes, want);
        assert_eq!(decode(&bytes).unwrap(), p);
    }

    #[test]
    fn a_double_and_a_historical_flag_use_their_wire_types() {
        let m = Metric {
            name: None,
            alias: Some(5),
            timestamp: None,
            datatype: None,
            is_historical: Some(true),
            is_transient: None,
            is_null: None,
            value: Some(MetricValue::Double(1.5)),
        };
        let bytes = prost::Message::encode_to_vec(&m);
        let mut want = vec![0x10, 0x05, 0x28, 0x01, 0x69]; // 2: alias, 5: is_historical, 13: fixed64
        want.extend_from_slice(&1.5f64.to_le_bytes());
        assert_eq!(bytes, want);
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let e = decode(&[0x12, 0xff, 0x01]).unwrap_err();
        assert!(e.contains("not a Sparkplug B payload"), "{e}");
    }
}
