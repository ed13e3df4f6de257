// Validate glTF / GLB files with the Khronos glTF validator (npm package `gltf-validator`).
//
//   node tests/gltf_validate.mjs PREFIX FILE...
//
// PREFIX is the folder the package was installed into (`npm install --prefix PREFIX
// gltf-validator@VERSION`). Prints one JSON object, {"FILE": {"numErrors", "numWarnings",
// "numInfos", "numHints", "messages": [{"code", "severity", "message", "pointer", "offset"}]}, ...};
// severity is 0 error, 1 warning, 2 info, 3 hint; a message has a JSON pointer or a byte offset
// (the other null). Exit status 0 when every file was validated
// (whatever it reports), 1 when a file could not be read or the validator failed.
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [prefix, ...files] = process.argv.slice(2);
if (!prefix || files.length === 0) {
    console.error("usage: node gltf_validate.mjs PREFIX FILE...");
    process.exit(1);
}
const require = createRequire(path.join(path.resolve(prefix), "node_modules", "_"));
const validator = require("gltf-validator");

const reports = {};
for (const file of files) {
    const bytes = new Uint8Array(await readFile(file));
    const report = await validator.validateBytes(bytes, {
        uri: path.basename(file),
        maxIssues: 0,
        writeTimestamp: false,
        // A GLB that wiltfit writes is self-contained: any external reference is a fault.
        externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
    });
    const { numErrors, numWarnings, numInfos, numHints, messages } = report.issues;
    reports[file] = {
        numErrors, numWarnings, numInfos, numHints,
        messages: messages.map(({ code, severity, message, pointer, offset }) => (
            { code, severity, message, pointer: pointer ?? null, offset: offset ?? null })),
    };
}
process.stdout.write(JSON.stringify(reports, null, 1) + "\n");
