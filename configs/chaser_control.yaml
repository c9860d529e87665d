env:
  game: chaser
model:
  critic: control
