B
backgroundJ =Ï»5ÜR3Ñ5Wüo7(ùµ5r×h6Fù?7Q‹y5