B
backgroundJ ½I74pB3ml§88Ö	ƒ7l,Æ1†è$9[šö8