//! Reads an MCAP file with the MCAP project's own Rust crate (`mcap` 0.26), another
//! implementation than the Python package that wrote it, and prints one JSON document on
//! stdout: the footer and the data section's CRC, the summary (statistics, chunk indexes,
//! channels and their schemas) and every message.
//!
//! First the crate's sans-I/O linear reader reads the whole file with every CRC check on (each
//! chunk's, the data section's, the summary section's; the crate's slice readers leave them
//! off by default), then the summary and the messages are read. Any failure is one line on
//! stderr and exit 1 (2 for bad arguments).

use std::collections::BTreeMap;
use std::process::ExitCode;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde_json::{Value, json};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let [_, path] = args.as_slice() else {
        eprintln!("usage: mcap-reader FILE.mcap");
        return ExitCode::from(2);
    };
    match read(path) {
        Ok(doc) => {
            println!("{doc}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("mcap-reader: {path}: {e}");
            ExitCode::from(1)
        }
    }
}

fn hex(data: &[u8]) -> String {
    data.iter().map(|b| format!("{b:02x}")).collect()
}

/// The largest record (or decompressed chunk) the checks accept [bytes].
const RECORD_LIMIT: usize = 1 << 28;

/// Reads every record of `file` with all CRC checks on; the number of records read.
fn check_crcs(file: &[u8]) -> Result<u64, Box<dyn std::error::Error>> {
    // A chunk's CRC is checked before any record of it is read (a damaged length inside an
    // unchecked chunk made the crate try to allocate exabytes), and no record, decompressed
    // chunk included, may claim more than RECORD_LIMIT bytes.
    let options = LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_record_length_limit(RECORD_LIMIT);
    let mut reader = LinearReader::new_with_options(options);
    let (mut offset, mut records) = (0usize, 0u64);
    while let Some(event) = reader.next_event() {
        let wanted = match event? {
            LinearReadEvent::ReadRequest(n) => n,
            LinearReadEvent::Record { .. } => {
                records += 1;
                continue;
            }
        };
        let n = wanted.min(file.len() - offset);
        reader.insert(n).copy_from_slice(&file[offset..offset + n]);
        reader.notify_read(n); // 0 at the end of the file
        offset += n;
    }
    Ok(records)
}

fn read(path: &str) -> Result<Value, Box<dyn std::error::Error>> {
    let file = std::fs::read(path)?;
    let records = check_crcs(&file)?;
    let footer = mcap::read::footer(&file)?;
    let summary = mcap::Summary::read(&file)?.ok_or("no summary section")?;
    let stats = summary.stats.as_ref().ok_or("no statistics record")?;

    // The data section's CRC as stored (the stream below checks it against the bytes).
    let mut data_section_crc = None;
    let mut chunk_crcs = Vec::new();
    for record in mcap::read::LinearReader::new(&file)? {
        match record? {
            Record::DataEnd(end) => data_section_crc = Some(end.data_section_crc),
            Record::Chunk { header, .. } => chunk_crcs.push(header.uncompressed_crc),
            _ => {}
        }
    }

    let mut messages: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    for message in mcap::MessageStream::new(&file)? {
        let message = message?;
        let data = if message.channel.message_encoding == "json" {
            json!(std::str::from_utf8(&message.data)?)
        } else {
            json!(hex(&message.data))
        };
        messages.entry(message.channel.topic.clone()).or_default().push(json!({
            "sequence": message.sequence,
            "log_time": message.log_time,
            "publish_time": message.publish_time,
            "data": data,
        }));
    }

    let channels: BTreeMap<String, Value> = summary
        .channels
        .values()
        .map(|c| {
            let schema = c.schema.as_ref().map(|s| {
                json!({"name": s.name, "encoding": s.encoding, "data": hex(&s.data)})
            });
            let counted = stats.channel_message_counts.get(&c.id).copied();
            (
                c.topic.clone(),
                json!({
                    "id": c.id,
                    "message_encoding": c.message_encoding,
                    "metadata": c.metadata,
                    "schema": schema,
                    "message_count": counted,
                }),
            )
        })
        .collect();
    Ok(json!({
        "records_checked": records,
        "footer": {"summary_start": footer.summary_start, "summary_crc": footer.summary_crc},
        "data_section_crc": data_section_crc,
        "chunk_crcs": chunk_crcs,
        "chunk_indexes": summary.chunk_indexes.len(),
        "statistics": {
            "message_count": stats.message_count,
            "schema_count": stats.schema_count,
            "channel_count": stats.channel_count,
            "chunk_count": stats.chunk_count,
            "message_start_time": stats.message_start_time,
            "message_end_time": stats.message_end_time,
        },
        "channels": channels,
        "messages": messages,
    }))
}
