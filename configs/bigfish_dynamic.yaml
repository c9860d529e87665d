env:
  game: bigfish
model:
  critic: dynamic
