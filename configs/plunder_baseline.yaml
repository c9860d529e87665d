env:
  game: plunder
model:
  critic: baseline
