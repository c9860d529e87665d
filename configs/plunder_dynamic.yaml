env:
  game: plunder
model:
  critic: dynamic
