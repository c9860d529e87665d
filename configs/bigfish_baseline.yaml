env:
  game: bigfish
model:
  critic: baseline
