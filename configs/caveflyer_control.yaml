env:
  game: caveflyer
model:
  critic: control
