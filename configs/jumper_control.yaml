env:
  game: jumper
model:
  critic: control
