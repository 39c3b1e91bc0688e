// Validates messages against Foxglove's published JSON schemas (@foxglove/schemas) with ajv.
// stdin: one JSON object a line, {"schema": "foxglove.SceneUpdate", "message": {...}} (a foxglove.* name: the
// published schema) or {"schema": NAME, "jsonschema": {...}, "message": {...}} (any other: the schema given).
// stdout: one JSON line {"checked": {schema: n}, "invalid": n, "errors": [the first 10]}; exit 1 when any is invalid.
import Ajv from "ajv";
import foxgloveSchemas from "@foxglove/schemas/jsonschema.js";
import { createInterface } from "node:readline";

const ajv = new Ajv({ strict: false, allErrors: true });
const compiled = new Map();
const checked = {};
const errors = [];
let invalid = 0;

function validator(line) {
  const key = line.jsonschema ? JSON.stringify(line.jsonschema) : line.schema;
  if (!compiled.has(key)) {
    const schema = line.jsonschema ?? foxgloveSchemas[line.schema.replace(/^foxglove\./, "")];
    if (!schema) throw new Error(`no published schema named ${line.schema}`);
    compiled.set(key, ajv.compile(schema));
  }
  return compiled.get(key);
}

for await (const text of createInterface({ input: process.stdin })) {
  if (!text.trim()) continue;
  const line = JSON.parse(text);
  const validate = validator(line);
  checked[line.schema] = (checked[line.schema] ?? 0) + 1;
  if (!validate(line.message)) {
    invalid += 1;
    if (errors.length < 10) errors.push({ schema: line.schema, errors: validate.errors.slice(0, 3) });
  }
}
console.log(JSON.stringify({ checked, invalid, errors }));
process.exit(invalid ? 1 : 0);
