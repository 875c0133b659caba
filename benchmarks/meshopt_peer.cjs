// Decode meshopt buffer views with the npm `meshoptimizer` decoder (the reference library's
// WebAssembly build), for bench_compressed.py: the same compressed bytes our decoder reads.
// usage: node meshopt_peer.cjs MODULE_DIR JOBS.json REPEATS
// JOBS.json: [{"src": path, "count": n, "stride": s, "mode": "ATTRIBUTES", "filter": "NONE",
//              "out": path or null}]; prints {"seconds": [best time per job]} as JSON.
'use strict';
const fs = require('fs');
const path = require('path');
const MeshoptDecoder = require(path.resolve(process.argv[2], 'meshopt_decoder.cjs'));
const jobs = JSON.parse(fs.readFileSync(process.argv[3], 'utf8'));
const repeats = Number(process.argv[4] || 1);

MeshoptDecoder.ready.then(() => {
  const seconds = [];
  for (const job of jobs) {
    const source = new Uint8Array(fs.readFileSync(job.src));
    const target = new Uint8Array(job.count * job.stride);
    let best = Infinity;
    for (let r = 0; r < repeats; r++) {
      const t0 = process.hrtime.bigint();
      MeshoptDecoder.decodeGltfBuffer(target, job.count, job.stride, source, job.mode, job.filter);
      best = Math.min(best, Number(process.hrtime.bigint() - t0) / 1e9);
    }
    if (job.out) fs.writeFileSync(job.out, target);
    seconds.push(best);
  }
  process.stdout.write(JSON.stringify({ seconds }) + '\n');
});
