env:
  game: fruitbot
model:
  critic: control
