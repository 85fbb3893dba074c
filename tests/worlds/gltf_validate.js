// Validate a glTF/GLB file with the Khronos glTF-Validator; print its JSON report.
// Usage: NODE_PATH=<dir>/node_modules node gltf_validate.js FILE
const fs = require("fs");
const validator = require("gltf-validator");

const path = process.argv[2];
validator
  .validateBytes(new Uint8Array(fs.readFileSync(path)), { maxIssues: 100 })
  .then((report) => console.log(JSON.stringify(report)))
  .catch((error) => {
    console.error(`${path}: ${error}`);
    process.exit(2);
  });
