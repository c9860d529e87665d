env:
  game: plunder
model:
  critic: control
