// node validate_gltf.mjs FILE.glb -> the Khronos glTF validator's report as JSON on stdout
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

const path = process.argv[2];
const report = await validator.validateBytes(new Uint8Array(await readFile(path)), { maxIssues: 100 });
console.log(JSON.stringify(report));
