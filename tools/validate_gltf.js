// Validate glTF/GLB files with the Khronos glTF validator (npm package gltf-validator).
// Usage: node tools/validate_gltf.js FILE... ; prints one JSON summary per file, exits 1 when
// any file has errors. NODE_PATH must reach the installed gltf-validator package.
const fs = require("fs");
const validator = require("gltf-validator");

async function main() {
  let failed = false;
  for (const file of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
      maxIssues: 50,
    });
    const issues = report.issues;
    console.log(JSON.stringify({
      file,
      errors: issues.numErrors,
      warnings: issues.numWarnings,
      messages: issues.messages.filter((m) => m.severity <= 1).slice(0, 20),
    }));
    if (issues.numErrors > 0) failed = true;
  }
  process.exit(failed ? 1 : 0);
}

main().catch((e) => { console.error(e); process.exit(2); });
