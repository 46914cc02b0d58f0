// Validates one glTF file with the Khronos glTF-Validator and prints its
// report as JSON on stdout. Exit status: 0 when the file has no errors and
// no warnings, 1 otherwise, 2 when it cannot be read.
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

const path = process.argv[2];
if (!path) {
  console.error("usage: node validate.mjs FILE.glb");
  process.exit(2);
}
let bytes;
try {
  bytes = new Uint8Array(await readFile(path));
} catch (e) {
  console.error(`${path}: ${e.message}`);
  process.exit(2);
}
const report = await validator.validateBytes(bytes, { uri: path, maxIssues: 1000 });
console.log(JSON.stringify(report, null, 1));
const { numErrors, numWarnings } = report.issues;
process.exit(numErrors === 0 && numWarnings === 0 ? 0 : 1);
