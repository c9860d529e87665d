env:
  game: bigfish
model:
  critic: control
