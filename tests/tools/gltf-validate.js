// Prints the Khronos glTF-Validator's report of a .glb as JSON: counts by severity and the
// messages. Usage: node gltf-validate.js FILE
const fs = require('fs');
const validator = require('gltf-validator');

const bytes = new Uint8Array(fs.readFileSync(process.argv[2]));
validator
  .validateBytes(bytes, { maxIssues: 100 })
  .then((report) => {
    const issues = report.issues;
    console.log(JSON.stringify({
      errors: issues.numErrors,
      warnings: issues.numWarnings,
      infos: issues.numInfos,
      hints: issues.numHints,
      messages: issues.messages,
    }));
  })
  .catch((error) => {
    console.error(`cannot validate ${process.argv[2]}: ${error}`);
    process.exit(2);
  });
