// The service's seed -> noise rule (docs/model-format.md, "How the service turns a seed
// into noise"), for acting with a model folder's policy.onnx outside Python.
//   node noise.mjs SEED BATCH CANDIDATES ACT_DIM [TAIL_STEPS]   prints {"u0": [...], "eps": [...]}
// Seeds are unsigned 64-bit integers; BigInt keeps them exact past 2**53.
const MASK = (1n << 64n) - 1n;
const GAMMA = 0x9e3779b97f4a7c15n;

// Output c (0-based) of SplitMix64 started from `seed`: mix(seed + (c + 1) * gamma).
export function splitmix64(seed, c) {
  let z = (seed + (BigInt(c) + 1n) * GAMMA) & MASK;
  z = ((z ^ (z >> 30n)) * 0xbf58476d1ce4e5b9n) & MASK;
  z = ((z ^ (z >> 27n)) * 0x94d049bb133111ebn) & MASK;
  return z ^ (z >> 31n);
}

// One standard normal per word: Box-Muller's cosine branch in float64, rounded to float32.
export function standardNormal(word) {
  const u1 = (Number(word >> 32n) + 1) * 2 ** -32; // (0, 1]: log never sees 0
  const u2 = Number(word & 0xffffffffn) * 2 ** -32; // [0, 1)
  return Math.fround(Math.sqrt(-2 * Math.log(u1)) * Math.cos(2 * Math.PI * u2));
}

// u0 [batch, candidates, actDim] and eps [tailSteps, batch, candidates, actDim], row-major
// Float32Arrays. Row i reads SplitMix64 from (seed + i) mod 2**64: u0[i] first, then its
// tail noise in (step, candidate, dim) order.
export function drawNoise(seed, batch, candidates, actDim, tailSteps = 0) {
  const perRow = candidates * actDim;
  const u0 = new Float32Array(batch * perRow);
  const eps = new Float32Array(tailSteps * batch * perRow);
  for (let i = 0; i < batch; i++) {
    const rowSeed = (BigInt(seed) + BigInt(i)) & MASK;
    for (let c = 0; c < perRow * (1 + tailSteps); c++) {
      const z = standardNormal(splitmix64(rowSeed, c));
      if (c < perRow) u0[i * perRow + c] = z;
      else {
        const k = Math.floor(c / perRow) - 1;
        eps[(k * batch + i) * perRow + (c % perRow)] = z;
      }
    }
  }
  return { u0, eps };
}

if (import.meta.url === `file://${process.argv[1]}`) {
  const [seed, batch, candidates, actDim, tailSteps = "0"] = process.argv.slice(2);
  if (actDim === undefined) {
    console.error("usage: node noise.mjs SEED BATCH CANDIDATES ACT_DIM [TAIL_STEPS]");
    process.exit(2);
  }
  const { u0, eps } = drawNoise(BigInt(seed), Number(batch), Number(candidates), Number(actDim), Number(tailSteps));
  console.log(JSON.stringify({ u0: Array.from(u0), eps: Array.from(eps) }));
}
