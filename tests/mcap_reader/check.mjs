// Independent check of mpcflight run logs, with none of our Python code:
//  * @mcap/core's stream reader walks every record (CRCs validated) and, for a finished file, its indexed
//    reader reads every message through the summary's chunk and message indexes; both must agree;
//  * protobuf messages are decoded with protobufjs from the FileDescriptorSet in the file, and each decoded
//    Foxglove message is validated against Foxglove's own published JSON Schema (@foxglove/schemas);
//  * JSON messages are parsed and validated against the JSON Schema their channel carries (ajv).
// Usage: node check.mjs [--allow-unfinished] FILE...   Prints one JSON line per file; exit 1 on any error.
import { readFile } from "node:fs/promises";

import * as foxgloveJsonSchemas from "@foxglove/schemas/jsonschema.js";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";
import Ajv from "ajv";

const MAX_ERRORS = 20;

function bufferReadable(buf) {
  return {
    size: async () => BigInt(buf.length),
    read: async (offset, size) => buf.subarray(Number(offset), Number(offset + size)),
  };
}

// protobufjs gives google.protobuf.Timestamp/Duration as {seconds, nanos}; Foxglove's JSON form is {sec, nsec}
function foxgloveJson(value) {
  if (Array.isArray(value)) return value.map(foxgloveJson);
  if (value !== null && typeof value === "object") {
    const keys = Object.keys(value);
    if (keys.length === 2 && "seconds" in value && "nanos" in value) {
      return { sec: Number(value.seconds), nsec: Number(value.nanos) };
    }
    // an unset sub-message (null here) is proto3's default: absent in the JSON form
    return Object.fromEntries(keys.filter((k) => value[k] !== null).map((k) => [k, foxgloveJson(value[k])]));
  }
  return value;
}

async function checkFile(path, handlers, allowUnfinished) {
  const buf = await readFile(path);
  const ajv = new Ajv({ strict: false, allErrors: false });
  const report = { file: path, complete: false, messages: 0, channels: 0, foxglove: 0, json: 0, errors: [] };
  const fail = (what) => {
    if (report.errors.length < MAX_ERRORS) report.errors.push(what);
  };
  const schemas = new Map();
  const channels = new Map();
  const decoders = new Map(); // channel id -> (data) => void
  const foxgloveValidators = new Map();

  const decoderFor = (channel) => {
    const schema = schemas.get(channel.schemaId);
    if (channel.messageEncoding === "protobuf") {
      if (!schema || schema.encoding !== "protobuf") throw new Error(`${channel.topic}: protobuf without a protobuf schema`);
      const type = protobufFromBinaryDescriptor(schema.data).lookupType(schema.name);
      const short = schema.name.startsWith("foxglove.") ? schema.name.slice("foxglove.".length) : undefined;
      const published = short && foxgloveJsonSchemas[short];
      if (!published) throw new Error(`${channel.topic}: schema '${schema.name}' is not one of Foxglove's`);
      let validate = foxgloveValidators.get(short);
      if (!validate) {
        validate = ajv.compile(published);
        foxgloveValidators.set(short, validate);
      }
      return (data) => {
        const msg = type.toObject(type.decode(data), { longs: Number, enums: Number, defaults: true, arrays: true });
        if (!validate(foxgloveJson(msg))) throw new Error(`not a valid ${schema.name}: ${ajv.errorsText(validate.errors)}`);
        report.foxglove += 1;
      };
    }
    if (channel.messageEncoding === "json") {
      if (!schema || schema.encoding !== "jsonschema") throw new Error(`${channel.topic}: JSON without a JSON Schema`);
      const parsed = JSON.parse(new TextDecoder().decode(schema.data));
      if (typeof parsed.title !== "string" || parsed.title === "") throw new Error(`${channel.topic}: untitled JSON Schema`);
      const validate = ajv.compile(parsed);
      return (data) => {
        const msg = JSON.parse(new TextDecoder().decode(data));
        if (!validate(msg)) throw new Error(`does not match its schema '${parsed.title}': ${ajv.errorsText(validate.errors)}`);
        report.json += 1;
      };
    }
    throw new Error(`${channel.topic}: unexpected message encoding '${channel.messageEncoding}'`);
  };

  const stream = new McapStreamReader({ decompressHandlers: handlers, validateCrcs: true });
  stream.append(new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength));
  const streamTimes = [];
  try {
    for (let record; (record = stream.nextRecord()); ) {
      if (record.type === "Schema") schemas.set(record.id, record);
      else if (record.type === "Channel") channels.set(record.id, record);
      else if (record.type === "Message") {
        report.messages += 1;
        streamTimes.push(record.logTime);
        if (record.logTime !== record.publishTime) fail(`message at ${record.logTime}: log_time != publish_time`);
        const channel = channels.get(record.channelId);
        if (!channel) {
          fail(`message on unknown channel ${record.channelId}`);
          continue;
        }
        let decode = decoders.get(record.channelId);
        if (!decode) {
          try {
            decode = decoderFor(channel);
          } catch (err) {
            fail(String(err.message ?? err));
            decode = () => {};
          }
          decoders.set(record.channelId, decode);
        }
        try {
          decode(record.data);
        } catch (err) {
          fail(`${channel.topic} at ${record.logTime}: ${err.message ?? err}`);
        }
      } else if (record.type === "Footer") report.complete = true;
    }
  } catch (err) {
    if (!allowUnfinished) fail(`stream reader: ${err.message ?? err}`);
    else report.stoppedAt = String(err.message ?? err);
  }
  if (!stream.done() && !allowUnfinished) fail("stream reader: the file does not end with a footer and magic");
  report.channels = channels.size;

  if (report.complete) {
    const indexed = await McapIndexedReader.Initialize({ readable: bufferReadable(buf), decompressHandlers: handlers });
    let count = 0;
    for await (const _ of indexed.readMessages()) count += 1;
    if (count !== report.messages) fail(`indexed reader read ${count} messages, the stream ${report.messages}`);
    const stats = indexed.statistics;
    if (stats && Number(stats.messageCount) !== report.messages) fail(`statistics say ${stats.messageCount} messages`);
    report.indexed = count;
  }
  for (let i = 1; i < streamTimes.length && report.mergedOrder !== false; i++) {
    if (streamTimes[i] < streamTimes[i - 1]) report.mergedOrder = false;
  }
  if (report.mergedOrder === undefined) report.mergedOrder = true;
  return report;
}

const args = process.argv.slice(2);
const allowUnfinished = args.includes("--allow-unfinished");
const files = args.filter((a) => !a.startsWith("--"));
if (files.length === 0) {
  console.error("usage: node check.mjs [--allow-unfinished] FILE...");
  process.exit(2);
}
const handlers = await loadDecompressHandlers();
let bad = 0;
for (const file of files) {
  let report;
  try {
    report = await checkFile(file, handlers, allowUnfinished);
  } catch (err) {
    report = { file, errors: [String(err.message ?? err)] };
  }
  if (report.errors.length) bad += 1;
  console.log(JSON.stringify(report));
}
process.exit(bad ? 1 : 0);
