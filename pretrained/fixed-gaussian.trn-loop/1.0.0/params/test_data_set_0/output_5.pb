B
backgroundJ P;4>P;4>P;4>P;4>P;4>P;4>P;4>P;4>